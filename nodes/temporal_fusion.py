"""``temporal_fusion`` node: the last K deskewed clouds in the newest frame (fusion.py).

Subscribes ``points/deskewed`` (PointCloud2), ``odom`` (Odometry: remap to
``odometry/georeferenced`` for the georeference node's output) and ``/tf_static``;
publishes ``points/fused``: the newest cloud's fields plus an ``age`` field (0 =
newest), header = the newest cloud's stamp and frame. A cloud waits (``max_wait_s``
of data time) until the odometry covers its stamp; gaps and time jumps reset the
window and are counted in the diagnostics.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np

from lidar_registration import msgs, se3
from lidar_registration.fusion import PoseBuffer, TemporalFusion, TemporalFusionConfig
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.runtime import OK, WARN, Node, QoS, run_node

NODE_NAME = "temporal_fusion"
MAX_PENDING = 8


class TemporalFusionNode(Node):
    """Fuses ``points/deskewed`` into ``points/fused``."""

    CONFIG_CLASS = TemporalFusionConfig

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.config: TemporalFusionConfig = self.declare_config(self.CONFIG_CLASS)
        self.fusion = TemporalFusion(self.config)
        self.poses = PoseBuffer(self.config.buffer_s, self.config.max_extrapolation_s,
                                self.config.odom_scale)
        self.pub = self.create_publisher("sensor_msgs/msg/PointCloud2", "points/fused",
                                         QoS.default())
        self.create_subscription("sensor_msgs/msg/PointCloud2", "points/deskewed",
                                 self.on_points, QoS.sensor_data())
        self.create_subscription("nav_msgs/msg/Odometry", "odom", self.on_odom,
                                 QoS.sensor_data(depth=50))
        self.tf = self.tf_buffer()
        self.pending: deque[tuple[Any, int, np.dtype]] = deque()   # (msg, stamp, point dtype)
        self.events: dict[str, int] = {}
        self.n_published = 0
        self.fuse_ms: list[float] = []
        self.frames_fused: list[int] = []

    def on_odom(self, msg: Any) -> None:
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        pose = msg.pose.pose
        o, p = pose.orientation, pose.position
        try:  # checked and normalised as convert.pose_to_matrix does; the matrix is made when
            # a cloud needs the pose (PoseBuffer.add_quat)
            q = se3.normalized_quat((o.x, o.y, o.z, o.w))
        except ValueError as exc:
            self.inputs.rejected("odom", "bad_quaternion", str(exc))
            return
        position = np.array([p.x, p.y, p.z])
        if not np.isfinite(position).all():     # (the rotation of a unit quaternion is)
            self.inputs.rejected("odom", "non_finite", "pose not finite")
            return
        last = self.poses.last_ns
        if last is not None and stamp < last - 1_000_000_000:
            self.get_logger().warning("odometry time jumped back: pose buffer and window reset")
            self.poses.clear()
            self.fusion.reset("time_jump")
            self._count("time_jump")
        if not self.poses.add_quat(stamp, q, position):
            self.inputs.rejected("odom", "stamp_not_increasing", f"stamp {stamp}")
            return
        self.inputs.used("odom")
        self._process_pending(stamp)

    def on_points(self, msg: Any) -> None:
        try:
            dtype = pc2.validate_cloud(msg)
        except pc2.CloudError as exc:
            self.inputs.rejected("points/deskewed", exc.reason, exc.detail)
            return
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        self.pending.append((msg, stamp, dtype))
        self.inputs.deferred("points/deskewed")
        while len(self.pending) > MAX_PENDING:
            _old, old_stamp, _ = self.pending.popleft()
            self.inputs.rejected("points/deskewed", "no_odometry",
                                 f"no odometry covering the cloud at {old_stamp}")
        self._process_pending(self.poses.last_ns or stamp)

    def _process_pending(self, now_ns: int) -> None:
        while self.pending:
            msg, stamp, dtype = self.pending[0]
            last = self.poses.last_ns
            covered = last is not None and last >= stamp
            waited = now_ns - stamp > self.config.max_wait_s * 1e9
            if not covered and not waited:
                return
            self.pending.popleft()
            self._fuse(msg, stamp, dtype)

    def _count(self, key: str) -> None:
        self.events[key] = self.events.get(key, 0) + 1

    def _fuse(self, msg: Any, stamp: int, dtype: np.dtype) -> None:
        cfg = self.config
        T_ob = self.poses.pose_at(stamp)
        if T_ob is None:
            self.inputs.rejected("points/deskewed", "no_odometry",
                                 f"no odometry pose at {stamp} ns")
            self.fusion.reset("no_odometry")
            self._count("no_odometry")
            return
        frame = msg.header.frame_id
        T_bs = self.tf.lookup(cfg.base_frame, frame)
        if T_bs is None:
            T_bs = np.eye(4)
            self.diagnostics.set("extrinsics", f"missing {cfg.base_frame} <- {frame}: identity")
        arr = pc2.read_points(msg, dtype=dtype)   # a view (validated): fusion.add keeps a copy
        times = pc2.point_stamps_ns(msg, arr)
        t0 = time.perf_counter()
        events = self.fusion.add(stamp, frame, arr, T_ob @ T_bs, times.field, times.convention,
                                 times.stamps_ns)
        for e in events:
            self.get_logger().warning(f"fusion window: {e}", throttle_duration_sec=5.0)
            self._count(e.split(":")[0].split(" ")[0])
        fused = self.fusion.fuse()
        self.fuse_ms.append((time.perf_counter() - t0) * 1e3)
        self.inputs.used("points/deskewed")
        cloud = pc2.create_cloud_from_array(msgs.make_header(fused.stamp_ns, fused.frame_id),
                                            fused.points, is_dense=fused.is_dense)
        self.pub.publish(cloud)
        self.n_published += 1
        self.frames_fused.append(fused.n_frames)
        if len(self.fuse_ms) > 1000:
            del self.fuse_ms[:500]
            del self.frames_fused[:500]
        self.diagnostics.set("frames_fused", fused.n_frames)
        self.diagnostics.set("points_fused", len(fused.points))
        self.diagnostics.set("fuse_ms", round(self.fuse_ms[-1], 3))
        self.diagnostics.set("window_resets", sum(self.fusion.resets.values()))
        if events:
            self.diagnostics.level(WARN, "; ".join(events))
        else:
            self.diagnostics.level(OK, f"fusing {fused.n_frames}/{cfg.window_size} frames")

    def summary(self) -> dict[str, Any]:
        """Frames fused, window events, timings."""
        ms = np.asarray(self.fuse_ms)
        return {"published": self.n_published,
                "frames_fused_median": float(np.median(self.frames_fused))
                if self.frames_fused else None,
                "window_events": dict(self.events), "resets": dict(self.fusion.resets),
                "fuse_ms_median": float(np.median(ms)) if len(ms) else None}

    def finalize(self, output_dir: Any) -> dict[str, str]:
        """Fuse what is still waiting (end of data); no product files."""
        while self.pending:
            msg, stamp, dtype = self.pending.popleft()
            self._fuse(msg, stamp, dtype)
        return {}

    def destroy_node(self) -> None:
        while self.pending:
            self.pending.popleft()
            self.inputs.rejected("points/deskewed", "shutdown", "cloud still waiting")
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Entry point (``ros2 run lidar_registration temporal_fusion``)."""
    return run_node(TemporalFusionNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
