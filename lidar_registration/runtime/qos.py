"""QoS profiles with ROS 2 semantics (rclpy's presets, compatibility rule)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["QoS", "qos_compatible"]


@dataclass(frozen=True)
class QoS:
    """A QoS profile: reliability, durability, history depth.

    Presets match rclpy: :meth:`default` (reliable, keep-last 10, volatile),
    :meth:`sensor_data` (best-effort, keep-last 5, volatile),
    :meth:`transient_local` (reliable, keep-last ``depth``, transient-local:
    maps and ``/tf_static``). Liveliness is AUTOMATIC with an infinite lease, as rmw
    sets it.
    """

    reliable: bool = True
    transient_local: bool = False
    depth: int = 10
    keep_all: bool = False

    @classmethod
    def default(cls, depth: int = 10) -> QoS:
        return cls(reliable=True, transient_local=False, depth=depth)

    @classmethod
    def sensor_data(cls, depth: int = 5) -> QoS:
        return cls(reliable=False, transient_local=False, depth=depth)

    @classmethod
    def transient_local(cls, depth: int = 1) -> QoS:  # noqa: F811 - preset named like rclpy
        return cls(reliable=True, transient_local=True, depth=depth)

    @property
    def reliability(self) -> str:
        return "reliable" if self.reliable else "best_effort"

    @property
    def durability(self) -> str:
        return "transient_local" if self.transient_local else "volatile"


def qos_compatible(offered: QoS, requested: QoS) -> tuple[bool, str]:
    """DDS request/offer rule, as ROS 2 applies it: ``(compatible, reason)``.

    A reliable reader does not match a best-effort writer; a transient-local reader
    does not match a volatile writer.
    """
    if requested.reliable and not offered.reliable:
        return False, "RELIABILITY: best-effort publisher, reliable subscription"
    if requested.transient_local and not offered.transient_local:
        return False, "DURABILITY: volatile publisher, transient-local subscription"
    return True, ""
