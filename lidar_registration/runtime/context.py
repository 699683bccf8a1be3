"""The backend interface the Node API is written against.

A backend is a :class:`Context`: it creates publishers, subscriptions and timers
for nodes on absolute topic names, and tells the time. Three implementations:
``replay.ReplayContext`` (in-process, bag time), ``dds.DdsContext`` (Cyclone DDS,
the ROS 2 wire) and ``rclpy_backend.RclpyContext`` (real rclpy, on robots).
"""

from __future__ import annotations

import abc
import contextlib
from collections.abc import Callable
from typing import Any

from lidar_registration.runtime.qos import QoS

__all__ = ["Context", "PublisherHandle", "SubscriptionHandle", "TimerHandle", "resolve_topic"]


class PublisherHandle(abc.ABC):
    @abc.abstractmethod
    def publish(self, msg: Any) -> None: ...

    def destroy(self) -> None:  # noqa: B027 - optional
        pass


class SubscriptionHandle:
    def destroy(self) -> None:
        pass


class TimerHandle:
    def cancel(self) -> None:
        pass


class Context(abc.ABC):
    """Backend: pub/sub/timers/clock for the nodes registered on it."""

    #: backend name: "replay", "dds", "rclpy"
    name = "abstract"

    def __init__(self) -> None:
        self.nodes: list[Any] = []
        self.use_sim_time = False

    def register_node(self, node: Any) -> None:
        self.nodes.append(node)

    def unregister_node(self, node: Any) -> None:
        if node in self.nodes:
            self.nodes.remove(node)

    @abc.abstractmethod
    def create_publisher(self, node: Any, typename: str, topic: str,
                         qos: QoS) -> PublisherHandle: ...

    @abc.abstractmethod
    def create_subscription(self, node: Any, typename: str, topic: str,
                            callback: Callable[[Any], None], qos: QoS) -> SubscriptionHandle: ...

    @abc.abstractmethod
    def create_timer(self, node: Any, period_ns: int,
                     callback: Callable[[], None]) -> TimerHandle: ...

    @abc.abstractmethod
    def now_ns(self) -> int: ...

    def backdated(self, stamp_ns: int) -> contextlib.AbstractContextManager:
        """A block whose publications happen, as far as the backend can, at ``stamp_ns``
        (a past bag time). Replay: the clock reads ``stamp_ns`` inside the block (its
        subscribers' callbacks included), so recordings log the messages there, and no
        timer fires; live backends: nothing (their clock is the wall's or /clock's)."""
        return contextlib.nullcontext()

    def spin(self) -> None:
        """Process callbacks until shutdown (live backends)."""
        raise NotImplementedError

    def shutdown(self) -> None:  # noqa: B027 - optional for backends
        pass


def resolve_topic(name: str, namespace: str = "/", remappings: dict[str, str] | None = None
                  ) -> str:
    """Fully qualified topic name, after remapping (ROS 2 rules, without substitutions).

    Remapping keys may be given relative or absolute; they match either the name as
    written or its resolved form.
    """
    remappings = remappings or {}
    if name in remappings:
        name = remappings[name]
    ns = namespace if namespace.startswith("/") else "/" + namespace
    if name.startswith("~"):
        raise ValueError("private (~) topic names are not supported")
    resolved = name if name.startswith("/") else (ns.rstrip("/") + "/" + name)
    if resolved in remappings:
        resolved = remappings[resolved]
        if not resolved.startswith("/"):
            resolved = ns.rstrip("/") + "/" + resolved
    return resolved
