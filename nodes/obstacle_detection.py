"""obstacle_detection node: ground removal, elevation grid, objects, tracks.

Subscribes ``points/fused`` (any cloud in a vehicle frame; the ``age`` field of a
fused cloud gives the number of fused frames), ``odom`` (optional ego pose when TF
has no ``map``/``odom`` -> cloud frame), ``/tf``, ``/tf_static``. Publishes
``obstacles/markers``, ``points/ground``, ``points/obstacles``, ``obstacles/grid``,
``/diagnostics``; ``finalize`` writes ``obstacles.json``.
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from lidar_registration import msgs
from lidar_registration.msgs.convert import pose_to_matrix
from lidar_registration.msgs.pointcloud2 import CloudError, read_points, validate_cloud
from lidar_registration.obstacle_output import (
    cloud_column,
    cloud_xyz32,
    cluster_cloud,
    grid_message,
    markers_message,
    subset_cloud,
)
from lidar_registration.obstacles import ObstacleDetectionConfig, detect_obstacles
from lidar_registration.runtime import ERROR, OK, WARN, Node, QoS, run_node
from lidar_registration.se3 import invert_T, se3_fraction
from lidar_registration.tracking import Tracker

MAX_RECORDS = 200_000


class ObstacleDetectionNode(Node):
    """The six-step sparse-LiDAR obstacle pipeline (steps 3-6) plus tracking."""

    CONFIG_CLASS = ObstacleDetectionConfig

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("obstacle_detection", **kwargs)
        self.config: ObstacleDetectionConfig = self.declare_config(self.CONFIG_CLASS)
        self.pub_markers = self.create_publisher("visualization_msgs/msg/MarkerArray",
                                                 "obstacles/markers", QoS.default())
        self.pub_ground = self.create_publisher("sensor_msgs/msg/PointCloud2",
                                                "points/ground", QoS.default())
        self.pub_obstacles = self.create_publisher("sensor_msgs/msg/PointCloud2",
                                                   "points/obstacles", QoS.default())
        self.pub_grid = self.create_publisher("nav_msgs/msg/OccupancyGrid", "obstacles/grid",
                                              QoS.default())
        self.create_subscription("sensor_msgs/msg/PointCloud2", "points/fused", self.on_points,
                                 QoS.sensor_data())
        self.create_subscription("nav_msgs/msg/Odometry", "odom", self.on_odom, QoS.default(50))
        self.tf = self.tf_buffer()
        self.tracker = Tracker(self.config.tracking)
        self.odom: deque = deque(maxlen=400)
        self.tracking_frame: str | None = None
        self.pose_source: tuple[str, str] | None = None
        self.prev_marker_ids: set[int] = set()
        self.height_prior = self.config.ground.sensor_height_m
        self.height_from_tf = False
        self.records: list[dict] = []
        self.n_frames_seen = 0
        self.last_ms = 0.0

    # -- inputs ----------------------------------------------------------------
    def on_odom(self, msg: Any) -> None:
        """Keep recent odometry poses (ego pose fallback when TF has no fixed frame)."""
        try:
            T = pose_to_matrix(msg.pose.pose)
        except ValueError as exc:
            self.inputs.rejected("odom", "bad_quaternion", str(exc))
            return
        if not np.all(np.isfinite(T)):
            self.inputs.rejected("odom", "non_finite_pose", "odometry pose has NaN/inf")
            return
        self.odom.append((msgs.stamp_to_ns(msg.header.stamp), T,
                          msg.header.frame_id.lstrip("/"), msg.child_frame_id.lstrip("/")))
        self.inputs.used("odom")

    def _fixed_pose(self, frame: str, stamp_ns: int) -> tuple[str, np.ndarray] | None:
        """``(fixed_frame, T_fixed_cloud)`` from TF (``fixed_frames`` in order), else from
        the ``odom`` topic, else None.

        The source in use is tried first, so tracking does not hop between frames (and
        reset) when another source is available only now and then."""
        sources = [("tf", f) for f in self.config.fixed_frames] + [("odom_topic", "")]
        if self.pose_source in sources:
            sources.remove(self.pose_source)
            sources.insert(0, self.pose_source)
        for source in sources:
            found = self._pose_from(source, frame, stamp_ns)
            if found is not None:
                self.pose_source = source
                return found
        return None

    def _pose_from(self, source: tuple[str, str], frame: str, stamp_ns: int
                   ) -> tuple[str, np.ndarray] | None:
        if source[0] == "tf":
            T = self.tf.lookup(source[1], frame, stamp_ns)
            return None if T is None else (source[1], T)
        if not self.odom:
            return None
        stamps = np.fromiter((o[0] for o in self.odom), np.int64, len(self.odom))
        i = int(np.argmin(np.abs(stamps - stamp_ns)))
        if abs(int(stamps[i]) - stamp_ns) > 100_000_000:
            return None
        _s, T_odom_child, parent, child = self.odom[i]
        # between two odometry poses: interpolate (SE(3) fraction of the relative motion)
        j = i + 1 if stamps[i] < stamp_ns else i - 1
        if 0 <= j < len(stamps) and stamps[j] != stamps[i]:
            w = (stamp_ns - int(stamps[i])) / (int(stamps[j]) - int(stamps[i]))
            if 0.0 <= w <= 1.0:
                T_j = self.odom[j][1]
                T_odom_child = T_odom_child @ se3_fraction(invert_T(T_odom_child) @ T_j, w)
        T_child_cloud = self.tf.lookup(child, frame, None)
        if T_child_cloud is None:
            return None
        return parent or "odom", T_odom_child @ T_child_cloud

    def on_points(self, msg: Any) -> None:
        """Detect and track obstacles in one cloud, publish the results."""
        t0 = time.perf_counter()
        try:
            dtype = validate_cloud(msg)
        except CloudError as e:
            self.inputs.rejected("points/fused", e.reason, e.detail)
            return
        if not all(n in dtype.names for n in "xyz"):
            self.inputs.rejected("points/fused", "no_xyz", "cloud has no x/y/z fields")
            return
        arr = read_points(msg, dtype=dtype).reshape(-1)
        stamp_ns = msgs.stamp_to_ns(msg.header.stamp)
        frame = msg.header.frame_id.lstrip("/")
        cfg = self.config
        # single precision (the detector's own), column-major (the detector's layout)
        xyz = cloud_xyz32(arr)
        n_frames = 1
        age = None
        if cfg.age_field in dtype.names and arr.size:
            # (contiguous copies of the fields: the detector gathers them several times)
            age = cloud_column(arr, cfg.age_field)
            if age.ndim != 1:       # (a sub-array field: no per-point age)
                age = None
            elif age.dtype.kind == "f":
                ok = np.isfinite(age)
                if ok.any():
                    n_frames = int(np.clip(np.nanmax(age[ok]), 0, 1000)) + 1
            else:                   # (integers are finite: the plain maximum)
                n_frames = min(max(int(age.max()), 0), 1000) + 1
        ring = None
        for name in cfg.ring_fields:
            if name in dtype.names and arr.size:
                ring = cloud_column(arr, name)
                break
        refl = None
        if cfg.ground.use_reflectance and cfg.reflectance_field in dtype.names:
            refl = np.asarray(arr[cfg.reflectance_field], dtype=float) / cfg.reflectance_scale
        if not self.height_from_tf and cfg.base_height_m >= 0.0:
            T_base_cloud = self.tf.lookup("base_link", frame, None)
            if T_base_cloud is not None:
                self.height_prior = cfg.base_height_m + float(T_base_cloud[2, 3])
                self.height_from_tf = True
                self.get_logger().info(f"ground prior from TF: frame origin "
                                       f"{self.height_prior:.2f} m above the road")
        det = detect_obstacles(xyz, cfg, n_frames=n_frames, reflectance=refl,
                               sensor_height_m=self.height_prior, point_age=age,
                               point_ring=ring)
        # a running estimate of the sensor height: slow exponential smoothing
        if det.ground.valid.any():
            self.height_prior = 0.8 * self.height_prior + 0.2 * det.ground.sensor_height_m

        # tracking in a fixed frame when the ego pose is known
        fixed = self._fixed_pose(frame, stamp_ns)
        track_frame, T_fixed_cloud = fixed if fixed is not None else (frame, np.eye(4))
        if track_frame != self.tracking_frame:
            if self.tracking_frame is not None:
                self.get_logger().warning(
                    f"tracking frame changed {self.tracking_frame} -> {track_frame}: reset")
            self.tracker.reset()
            self.tracking_frame = track_frame
        R = T_fixed_cloud[:3, :3]
        centers_fixed = det.centers @ R.T + T_fixed_cloud[:3, 3]
        yaw_off = float(np.arctan2(R[1, 0], R[0, 0]))
        det_track = np.zeros(det.n_objects, dtype=np.int64)
        if cfg.tracking.enabled:
            det_track = self.tracker.update(stamp_ns, centers_fixed, det.sizes,
                                            det.yaws + yaw_off)
        else:
            det_track = np.arange(det.n_objects, dtype=np.int64)
        by_id = {t.id: t for t in self.tracker.tracks}
        vel_fixed = np.array([by_id[i].velocity if i in by_id else np.zeros(2)
                              for i in det_track]).reshape(-1, 2)
        confirmed = np.array([bool(by_id[i].confirmed) if i in by_id else False
                              for i in det_track], dtype=bool)
        vel_cloud = (np.c_[vel_fixed, np.zeros(len(vel_fixed))] @ R)[:, :2]

        header = msg.header
        ids_now = {int(i) for i in det_track}
        stale = sorted(self.prev_marker_ids - ids_now)
        self.prev_marker_ids = ids_now
        self.pub_markers.publish(markers_message(header, det, det_track, vel_cloud, confirmed,
                                                 stale))
        # (ground points are finite: no is_dense pass over them)
        self.pub_ground.publish(subset_cloud(header, arr, det.ground.is_ground, is_dense=True))
        # the object points once by index (a few thousand of the cloud's points)
        obj = np.flatnonzero(det.point_cluster >= 0)
        cluster_of_pt = np.take(det.point_cluster, obj)
        self.pub_obstacles.publish(cluster_cloud(header, xyz[obj],
                                                 cluster_of_pt, np.take(det_track, cluster_of_pt),
                                                 is_dense=True))
        self.pub_grid.publish(grid_message(header, det, cfg, -det.ground.sensor_height_m))
        self.last_ms = (time.perf_counter() - t0) * 1e3
        self.n_frames_seen += 1
        self._record(stamp_ns, frame, track_frame, fixed is not None, n_frames, det,
                     det_track, centers_fixed, yaw_off)
        self.inputs.used("points/fused")

    def _record(self, stamp_ns, frame, track_frame, fixed_ok, n_frames, det, det_track,
                centers_fixed, yaw_off) -> None:
        if len(self.records) >= MAX_RECORDS:
            return
        # rounded as arrays, then plain Python lists (no per-value round())
        cols = zip(det_track.tolist(), np.round(det.centers, 3).tolist(),
                   np.round(det.sizes, 3).tolist(), np.round(det.yaws, 4).tolist(),
                   np.round(centers_fixed, 3).tolist(), np.round(det.yaws + yaw_off, 4).tolist(),
                   det.n_points.tolist(), det.n_cells.tolist())
        dets = [{"track_id": int(tid), "center": c, "size_lwh": sz, "yaw_rad": yw,
                 "center_fixed": cf, "yaw_fixed_rad": yf, "n_points": int(npt),
                 "n_cells": int(nc)}
                for tid, c, sz, yw, cf, yf, npt, nc in cols]
        trs = self.tracker.tracks
        # (x, y, vx, vy, z, l, w, h) of every track, rounded at once
        tab = np.round(np.array([[*t.kf.x[:, 0], t.z, *t.size] for t in trs]).reshape(-1, 8),
                       3).tolist()
        yaws = np.round(np.array([t.yaw for t in trs], dtype=float), 4).tolist()
        tracks = [{
            "id": t.id, "position": row[0:2], "velocity": row[2:4], "z": row[4],
            "size_lwh": row[5:8], "yaw_rad": yw, "confirmed": bool(t.confirmed),
            "hits": t.hits, "misses": t.misses,
        } for t, row, yw in zip(trs, tab, yaws)]
        self.records.append({
            "stamp_ns": int(stamp_ns), "frame_id": frame, "tracking_frame": track_frame,
            "tracking_fixed": bool(fixed_ok), "n_fused_frames": int(n_frames),
            "density_threshold": int(det.density_threshold),
            "sensor_height_m": round(float(det.ground.sensor_height_m), 3),
            "n_ground": det.ground.n_ground, "detections": dets, "tracks": tracks,
        })

    # -- diagnostics / products -------------------------------------------------
    def update_diagnostics(self) -> None:
        """Counts, timing and the tracking frame on /diagnostics."""
        d = self.diagnostics
        d.set("frames", self.n_frames_seen)
        d.set("last_ms", round(self.last_ms, 2))
        d.set("tracks", len(self.tracker.tracks))
        d.set("tracking_frame", self.tracking_frame or "")
        d.set("sensor_height_m", round(self.height_prior, 3))
        if self.records:
            d.set("objects", len(self.records[-1]["detections"]))
        if self.n_frames_seen == 0:
            d.level(WARN, "no cloud yet")
        elif self.tracking_frame and self.tracking_frame not in self.config.fixed_frames:
            d.level(WARN, "no ego pose: tracking in the vehicle frame (relative velocities)")
        elif self.inputs.as_dict().get("points/fused", {}).get("rejected", 0) > 0:
            d.level(WARN, "some clouds rejected")
        else:
            d.level(OK, "ok")
        if self.tracker.resets > 10:
            d.level(ERROR, f"tracker reset {self.tracker.resets} times (time jumps)")

    def summary(self) -> dict[str, Any]:
        """Frames processed, objects per frame, tracks, the tracking frame."""
        n_det = [len(r["detections"]) for r in self.records]
        return {"frames": self.n_frames_seen,
                "mean_objects_per_frame": float(np.mean(n_det)) if n_det else 0.0,
                "tracks_created": self.tracker.next_id - 1,
                "tracking_frame": self.tracking_frame, "tracker_resets": self.tracker.resets}

    def finalize(self, output_dir: Path) -> dict[str, str]:
        """Write ``obstacles.json``: per frame detections and tracks."""
        output_dir = Path(output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        cfg = self.config
        doc = {"node": "obstacle_detection",
               "grid": {"x_min_m": cfg.x_min_m, "x_max_m": cfg.range_ahead_m,
                        "lateral_m": cfg.lateral_m, "mode": cfg.mode},
               "frames": self.records, "summary": self.summary()}
        (output_dir / "obstacles.json").write_text(json.dumps(doc))
        return {"obstacles": "obstacles.json"}


def main(args: Any = None) -> None:
    """Entry point (``ros2 run lidar_registration obstacle_detection``)."""
    run_node(ObstacleDetectionNode, args)


if __name__ == "__main__":
    main()
