"""rclpy backend: the nodes inside a real ROS 2 installation (robots).

Minimal on purpose: messages stay the one message model (rosbags dataclasses) and cross into
rclpy as serialised CDR (rclpy's ``publish(bytes)`` and ``create_subscription(..., raw=True)``),
so no conversion code between two message classes exists. The rclpy message classes are
imported dynamically (``rosidl_runtime_py.utilities.get_message``) only to name the type.
Each of our nodes gets its own ``rclpy`` node (name, namespace, ``use_sim_time``), spun by a
single-threaded executor.

Not exercised here (rclpy cannot be installed in this environment): the DDS backend
(``runtime.dds``) is what the tests run; this file follows rclpy's documented API
(Humble..Jazzy).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from lidar_registration import msgs
from lidar_registration.runtime.context import (
    Context,
    PublisherHandle,
    SubscriptionHandle,
    TimerHandle,
)
from lidar_registration.runtime.qos import QoS

__all__ = ["RclpyContext"]


def _rclpy_qos(qos: QoS) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if qos.keep_all else HistoryPolicy.KEEP_LAST,
        depth=max(1, qos.depth),
        reliability=ReliabilityPolicy.RELIABLE if qos.reliable
        else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if qos.transient_local
        else DurabilityPolicy.VOLATILE)


class _Pub(PublisherHandle):
    def __init__(self, rnode: Any, pub: Any, typename: str) -> None:
        self._rnode, self._pub, self._typename = rnode, pub, typename

    def publish(self, msg: Any) -> None:
        self._pub.publish(msgs.serialize(msg, self._typename))

    def destroy(self) -> None:
        self._rnode.destroy_publisher(self._pub)


class _Sub(SubscriptionHandle):
    def __init__(self, rnode: Any, sub: Any) -> None:
        self._rnode, self._sub = rnode, sub

    def destroy(self) -> None:
        self._rnode.destroy_subscription(self._sub)


class _Timer(TimerHandle):
    def __init__(self, timer: Any) -> None:
        self._timer = timer

    def cancel(self) -> None:
        self._timer.cancel()


class RclpyContext(Context):
    """Runtime backend on rclpy (initialises rclpy if needed)."""

    name = "rclpy"

    def __init__(self, args: list[str] | None = None) -> None:
        super().__init__()
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self._rclpy = rclpy
        if not rclpy.ok():
            rclpy.init(args=args)
        self._executor = SingleThreadedExecutor()
        self._rnodes: dict[int, Any] = {}
        self._stop = threading.Event()

    def _rnode(self, node: Any) -> Any:
        rnode = self._rnodes.get(id(node))
        if rnode is None:
            from rclpy.parameter import Parameter

            ns = node.get_namespace() if hasattr(node, "get_namespace") else "/"
            rnode = self._rclpy.create_node(
                node.get_name(), namespace=ns,
                parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL,
                                               bool(self.use_sim_time))])
            self._rnodes[id(node)] = rnode
            self._executor.add_node(rnode)
        return rnode

    def register_node(self, node: Any) -> None:
        super().register_node(node)
        self._rnode(node)

    def unregister_node(self, node: Any) -> None:
        super().unregister_node(node)
        rnode = self._rnodes.pop(id(node), None)
        if rnode is not None:
            self._executor.remove_node(rnode)
            rnode.destroy_node()

    @staticmethod
    def _msg_class(typename: str) -> type:
        from rosidl_runtime_py.utilities import get_message

        return get_message(typename)

    def create_publisher(self, node: Any, typename: str, topic: str, qos: QoS) -> _Pub:
        rnode = self._rnode(node)
        pub = rnode.create_publisher(self._msg_class(typename), topic, _rclpy_qos(qos))
        return _Pub(rnode, pub, typename)

    def create_subscription(self, node: Any, typename: str, topic: str,
                            callback: Callable[[Any], None], qos: QoS) -> _Sub:
        rnode = self._rnode(node)

        def on_raw(data: bytes) -> None:
            callback(msgs.deserialize(data, typename))

        sub = rnode.create_subscription(self._msg_class(typename), topic, on_raw,
                                        _rclpy_qos(qos), raw=True)
        return _Sub(rnode, sub)

    def create_timer(self, node: Any, period_ns: int, callback: Callable[[], None]) -> _Timer:
        return _Timer(self._rnode(node).create_timer(period_ns * 1e-9, callback))

    def now_ns(self) -> int:
        if self._rnodes:
            return next(iter(self._rnodes.values())).get_clock().now().nanoseconds
        import time

        return time.time_ns()

    def spin(self) -> None:
        while not self._stop.is_set() and self._rclpy.ok():
            self._executor.spin_once(timeout_sec=0.1)

    def request_shutdown(self) -> None:
        self._stop.set()

    def shutdown(self) -> None:
        self._stop.set()
        for rnode in list(self._rnodes.values()):
            self._executor.remove_node(rnode)
            rnode.destroy_node()
        self._rnodes.clear()
        if self._rclpy.ok():
            self._rclpy.shutdown()
