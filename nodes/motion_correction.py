"""``motion_correction`` node: deskew each sweep to one target time (motion.py).

Subscribes ``points`` (PointCloud2, sensor QoS), ``imu/data`` (Imu, angular rate),
``odom`` (Odometry: remap to ``odometry/georeferenced`` to use the georeference
node's output) and ``/tf_static`` (``base_link -> lidar``); publishes
``points/deskewed``: the same points in the same order and count and the same
fields, header stamped at the target time, per-point time field rewritten relative
to the new stamp (a float32 ``time`` field is appended when the input had none,
see docs/MOTION.md). A sweep waits (``max_wait_s`` of data time) until the IMU and
odometry cover it; without either, the constant-velocity fallback runs and the
diagnostics say so.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np

from lidar_registration import msgs, se3
from lidar_registration.motion import (
    MotionCorrectionConfig,
    MotionCorrector,
    MotionUnavailable,
    append_time_field,
    rewrite_time_field,
)
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.runtime import OK, WARN, Node, QoS, run_node

NODE_NAME = "motion_correction"
MAX_PENDING = 8


class _Pending:
    __slots__ = ("array", "xyz", "finite", "header_ns", "frame_id", "stamps_ns", "valid",
                 "times", "source", "t_hi_ns", "height", "width")

    def __init__(self, **kw: Any) -> None:
        for k, v in kw.items():
            setattr(self, k, v)


def _xyz_columns(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz (N, 3), finite (N,))``: the x, y, z of a structured array (the values of
    ``np.column_stack`` of the fields) as a column-major array, so that each coordinate is
    one contiguous column for the column-wise deskew; and which points are finite."""
    x, y, z = arr["x"], arr["y"], arr["z"]
    rows = np.empty((3, len(arr)), dtype=np.result_type(x, y, z))
    rows[0] = x
    rows[1] = y
    rows[2] = z
    # x + y + z is finite iff all three are, unless the sum overflows: decide those exactly
    with np.errstate(over="ignore", invalid="ignore"):
        finite = np.isfinite(rows[0] + rows[1] + rows[2])
    if not finite.all():
        bad = ~finite
        finite[bad] = np.isfinite(rows[:, bad]).all(axis=0)
    return rows.T, finite


class MotionCorrectionNode(Node):
    """Deskews ``points`` into ``points/deskewed``."""

    CONFIG_CLASS = MotionCorrectionConfig

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.config: MotionCorrectionConfig = self.declare_config(self.CONFIG_CLASS)
        self.corrector = MotionCorrector(self.config)
        self.pub = self.create_publisher("sensor_msgs/msg/PointCloud2", "points/deskewed",
                                         QoS.default())
        self.create_subscription("sensor_msgs/msg/PointCloud2", "points", self.on_points,
                                 QoS.sensor_data())
        self.create_subscription("sensor_msgs/msg/Imu", "imu/data", self.on_imu,
                                 QoS.sensor_data(depth=1000))  # 5 s at 200 Hz, see georeference
        self.create_subscription("nav_msgs/msg/Odometry", "odom", self.on_odom,
                                 QoS.sensor_data(depth=250))
        self.tf = self.tf_buffer()
        self.pending: deque[_Pending] = deque()
        self.counts: dict[str, int] = {}
        self.time_sources: dict[str, int] = {}
        self.motion_sources: dict[str, int] = {}
        self.spans_s: list[float] = []
        self.deskew_ms: list[float] = []
        self._last_data_ns: int | None = None

    # -- inputs -------------------------------------------------------------
    def on_imu(self, msg: Any) -> None:
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        av = msg.angular_velocity
        x, y, z = float(av.x), float(av.y), float(av.z)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            self.inputs.rejected("imu/data", "non_finite", "angular_velocity not finite")
            return
        w = np.array([x, y, z])
        last = self.corrector.ego.imu.last_ns
        if last is not None and stamp < last - 1_000_000_000:
            self._time_jump(f"IMU stamp {stamp} jumped back from {last}")
        if not self.corrector.ego.add_imu(stamp, w):
            self.inputs.rejected("imu/data", "stamp_not_increasing", f"stamp {stamp}")
            return
        self.inputs.used("imu/data")
        self._data_time(stamp)

    def on_odom(self, msg: Any) -> None:
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        pose = msg.pose.pose
        o = pose.orientation
        try:  # checked and normalised as convert.pose_to_matrix does; the rotation itself is
            # made later, with the other new samples in one batch (add_odometry_quat)
            q = se3.normalized_quat((o.x, o.y, o.z, o.w))
        except ValueError as exc:
            self.inputs.rejected("odom", "bad_quaternion", str(exc))
            return
        p, lin, ang = pose.position, msg.twist.twist.linear, msg.twist.twist.angular
        vals = np.array([p.x, p.y, p.z, lin.x, lin.y, lin.z, ang.x, ang.y, ang.z])
        if not np.isfinite(vals[:6]).all():     # (the pose's rotation is finite: unit q)
            self.inputs.rejected("odom", "non_finite", "pose or twist not finite")
            return
        last = self.corrector.ego.odom.last_ns
        if last is not None and stamp < last - 1_000_000_000:
            self._time_jump(f"odometry stamp {stamp} jumped back from {last}")
        if not self.corrector.ego.add_odometry_quat(stamp, q, vals[0:3], vals[3:6], vals[6:9]):
            self.inputs.rejected("odom", "stamp_not_increasing", f"stamp {stamp}")
            return
        self.inputs.used("odom")
        self._data_time(stamp)

    def _time_jump(self, detail: str) -> None:
        self.get_logger().warning(f"time jump ({detail}): ego-motion buffers reset")
        self.corrector.ego.clear()
        self.corrector.cv.reset()
        self.counts["time_jumps"] = self.counts.get("time_jumps", 0) + 1
        self._last_data_ns = None

    def _data_time(self, stamp_ns: int) -> None:
        self._last_data_ns = stamp_ns if self._last_data_ns is None else max(
            self._last_data_ns, stamp_ns)
        self._process_pending()

    def on_points(self, msg: Any) -> None:
        try:
            dtype = pc2.validate_cloud(msg)
        except pc2.CloudError as exc:
            self.inputs.rejected("points", exc.reason, exc.detail)
            return
        arr = pc2.copy_points(pc2.read_points(msg, dtype=dtype)).reshape(-1)
        if not arr.dtype.isnative:  # native byte order: a time field appended later must
            arr = arr.astype(arr.dtype.newbyteorder("="))  # not mix byte orders
        header_ns = msgs.stamp_to_ns(msg.header.stamp)
        if arr.size == 0:
            self.inputs.rejected("points", "empty_cloud", "cloud without points")
            return
        if not all(c in (dtype.names or ()) for c in "xyz"):
            self.inputs.rejected("points", "no_xyz", "cloud has no x/y/z fields")
            return
        xyz, finite = _xyz_columns(arr)
        times = pc2.point_stamps_ns(msg, arr)
        columns = None
        if self.config.column_field:
            if self.config.column_field not in dtype.names:
                self.inputs.rejected("points", "no_column_field",
                                     f"field {self.config.column_field!r} not in the cloud")
                return
            columns = arr[self.config.column_field]
        try:
            stamps, valid, source = self.corrector.per_point_times(
                xyz, header_ns, times.stamps_ns, times.valid, times.source,
                width=int(msg.width), columns=columns)
        except MotionUnavailable as exc:
            self.inputs.rejected("points", exc.reason, exc.detail)
            return
        if times.stamps_ns is None:
            self.get_logger().info(f"no time field in the cloud: per-point times from {source}",
                                   throttle_duration_sec=30.0)
        usable = valid & finite
        all_usable = bool(usable.all())
        s_use = stamps if all_usable else stamps[usable]
        span_s = float(np.ptp(s_use)) * 1e-9 if len(s_use) else 0.0
        if span_s > self.config.max_sweep_s:  # said now, not after waiting for ego-motion
            self.inputs.rejected("points", "sweep_too_long", f"per-point times span "
                                 f"{span_s:.3f} s > max_sweep_s {self.config.max_sweep_s}")
            return
        t_hi = int(s_use.max()) if len(s_use) else header_ns
        t_hi = max(t_hi, header_ns) + round(self.config.lidar_clock_offset_s * 1e9)
        self.pending.append(_Pending(array=arr, xyz=xyz, finite=finite, header_ns=header_ns,
                                     frame_id=msg.header.frame_id, stamps_ns=stamps,
                                     valid=valid, times=times, source=source, t_hi_ns=t_hi,
                                     height=int(msg.height), width=int(msg.width)))
        self.inputs.deferred("points")
        while len(self.pending) > MAX_PENDING:
            old = self.pending.popleft()
            self.inputs.rejected("points", "ego_motion_timeout",
                                 f"no IMU/odometry covering the sweep at {old.header_ns}")
        self._data_time(header_ns)

    # -- processing ---------------------------------------------------------------
    def _ready(self, p: _Pending) -> bool:
        ego = self.corrector.ego
        if not ego.has_imu and not ego.has_odom:
            return True                         # constant-velocity fallback: nothing to wait for
        covered = ego.covered_until_ns()
        if covered is not None and covered >= p.t_hi_ns:
            return True
        now = self._last_data_ns or p.t_hi_ns
        return now - p.t_hi_ns > self.config.max_wait_s * 1e9

    def _process_pending(self) -> None:
        while self.pending and self._ready(self.pending[0]):
            p = self.pending.popleft()
            try:
                self._deskew(p)
            except Exception as exc:  # noqa: BLE001 - runs in another message's callback:
                # the sweep must still be accounted, and the next ones processed
                self.inputs.rejected("points", "deskew_failed", f"{type(exc).__name__}: {exc}")

    def _deskew(self, p: _Pending) -> None:
        cfg = self.config
        T_bl = self.tf.lookup(cfg.base_frame, p.frame_id)
        if T_bl is None:
            T_bl = np.eye(4)
            self.get_logger().warning(
                f"no transform {cfg.base_frame} <- {p.frame_id}: lever arm taken as zero",
                throttle_duration_sec=10.0)
            self.diagnostics.set("extrinsics", "missing (identity used)")
        t0 = time.perf_counter()
        try:
            res = self.corrector.correct(p.xyz, p.stamps_ns, p.valid, p.header_ns, p.source,
                                         T_bl, finite=p.finite)
        except MotionUnavailable as exc:
            self.inputs.rejected("points", exc.reason, exc.detail)
            self.diagnostics.level(WARN, f"sweep rejected: {exc.reason}")
            return
        self.deskew_ms.append((time.perf_counter() - t0) * 1e3)
        source = p.source
        out = p.array
        pts = res.points
        if not p.finite.all():      # a non-finite input point goes out as NaN
            pts = np.where(p.finite[:, None], pts, np.nan)
        out["x"], out["y"], out["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if p.times.stamps_ns is not None:
            out = rewrite_time_field(out, p.times.field, p.times.convention, res.stamps_ns,
                                     res.valid, res.target_ns, copy=False)
        elif cfg.add_time_field:
            out = append_time_field(out, res.stamps_ns, res.target_ns)
        # is_dense from the coordinates just written (what create_cloud_from_array would
        # compute from the fields, when the fields hold them exactly)
        dense = (bool(np.isfinite(pts).all())
                 if all(out.dtype.fields[c][0] == pts.dtype for c in "xyz") else None)
        frame = cfg.output_frame or p.frame_id
        header = msgs.make_header(res.target_ns, frame)
        cloud = pc2.create_cloud_from_array(header, out.reshape(p.height, p.width)
                                            if p.height * p.width == len(out) else out,
                                            is_dense=dense)
        self.pub.publish(cloud)
        self.inputs.used("points")
        self.time_sources[source] = self.time_sources.get(source, 0) + 1
        self.motion_sources[res.motion_source] = self.motion_sources.get(res.motion_source,
                                                                         0) + 1
        self.spans_s.append(res.span_s)
        if len(self.spans_s) > 1000:
            del self.spans_s[:500]
            del self.deskew_ms[:500]
        self.diagnostics.set("time_source", source)
        self.diagnostics.set("motion_source", res.motion_source)
        self.diagnostics.set("sweep_span_s", round(res.span_s, 6))
        self.diagnostics.set("deskew_ms", round(self.deskew_ms[-1], 3))
        self.diagnostics.set("pending", len(self.pending))
        if res.motion_source.startswith("constant_velocity"):
            self.get_logger().warning("no IMU and no odometry: constant-velocity fallback "
                                      f"({res.motion_source})", throttle_duration_sec=10.0)
            self.diagnostics.level(WARN, "constant-velocity fallback (no IMU, no odometry)")
        elif res.warnings:
            self.diagnostics.level(WARN, "; ".join(res.warnings))
        elif "imu" not in res.motion_source or "odom" not in res.motion_source:
            self.diagnostics.level(WARN, f"partial ego-motion: {res.motion_source}")
        else:
            self.diagnostics.level(OK, "deskewing")

    # -- reports --------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Where times and motion came from, sweep spans and timings."""
        spans = np.asarray(self.spans_s)
        ms = np.asarray(self.deskew_ms)
        return {
            "time_sources": dict(self.time_sources),
            "motion_sources": dict(self.motion_sources),
            "sweep_span_s_median": float(np.median(spans)) if len(spans) else None,
            "deskew_ms_median": float(np.median(ms)) if len(ms) else None,
            "pending_at_end": len(self.pending),
            "time_jumps": self.counts.get("time_jumps", 0),
            "target_time": self.config.target_time,
        }

    def finalize(self, output_dir: Any) -> dict[str, str]:
        """Deskew what is still waiting (end of data), then nothing to write."""
        while self.pending:
            self._deskew(self.pending.popleft())
        return {}

    def destroy_node(self) -> None:
        while self.pending:
            self.inputs.rejected("points", "shutdown", "sweep still waiting at shutdown")
            self.pending.popleft()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Entry point (``ros2 run lidar_registration motion_correction``)."""
    return run_node(MotionCorrectionNode, args)


if __name__ == "__main__":
    raise SystemExit(main())

