"""``map_building`` node: GNSS-anchored scan-to-map registration (lidar_registration.mapping).

Subscribes ``points/georeferenced`` (PointCloud2 in the map frame, NaN for invalid points)
and ``odometry/georeferenced`` (Odometry with covariance: the prior and its confidence),
``save_map`` (std_msgs/String: a directory, empty for the ``output_dir`` parameter).
With ``input_mode: sensor`` the clouds are raw sensor-frame scans (remap ``points/
georeferenced`` to ``points``) and the node is pure LiDAR odometry.

Publishes ``map`` (PointCloud2, transient-local, every ``map_publish_period_s``),
``map/path`` (keyframe poses), ``odometry/mapped`` (the refined pose with covariance),
``map/planes`` (MarkerArray, when ``planes.enabled``; at most every
``planes_publish_period_s``, when the planar map changed) and ``/diagnostics`` (ICP fitness,
inlier RMSE, correction size, degeneracy, mode). ``finalize(output_dir)`` (and the
``save_map`` trigger) write ``map.las`` (CRS from ``map_projection`` / ``datum_*`` /
``utm_epsg``), ``map.ply``, ``map.pcd``, ``planes.json``, ``map_scans.json`` and
``trajectory_mapped.tum``.
"""

from __future__ import annotations

import bisect
import json
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import msgs
from lidar_registration.arrays import finite_rows
from lidar_registration.map_io import save_map
from lidar_registration.mapping import MapBuildingConfig, Mapper, _rotation_of, map_crs
from lidar_registration.msgs import convert
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.runtime import OK, WARN, Node, QoS, run_node
from lidar_registration.se3 import PoseTrajectory, normalized_quat

NODE_NAME = "map_building"
POINTS = "points/georeferenced"
ODOM = "odometry/georeferenced"
MAX_PENDING = 8


class MapBuildingNode(Node):
    """Builds the map from georeferenced clouds and publishes it."""

    CONFIG_CLASS = MapBuildingConfig

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        # atomic checkpoints of the map (lidar_registration.map_checkpoint, RELIABILITY.md)
        self.declare_parameter("checkpoint_path", "")
        self.declare_parameter("checkpoint_interval_s", 0.0)
        self.config: MapBuildingConfig = self.declare_config(self.CONFIG_CLASS)
        cfg = self.config
        self.mapper = Mapper(cfg)
        self.pub_map = self.create_publisher("sensor_msgs/msg/PointCloud2", "map",
                                             QoS.transient_local())
        self.pub_path = self.create_publisher("nav_msgs/msg/Path", "map/path", QoS.default())
        self.pub_odom = self.create_publisher("nav_msgs/msg/Odometry", "odometry/mapped",
                                              QoS.default())
        self.pub_planes = (self.create_publisher("visualization_msgs/msg/MarkerArray",
                                                 "map/planes", QoS.transient_local())
                           if self.mapper.planar_map is not None else None)
        self.create_subscription("sensor_msgs/msg/PointCloud2", POINTS, self.on_points,
                                 QoS.sensor_data())
        self.create_subscription("nav_msgs/msg/Odometry", ODOM, self.on_odom,
                                 QoS.sensor_data(depth=100))
        self.create_subscription("std_msgs/msg/String", "save_map", self.on_save_map,
                                 QoS.default())
        # datum of the map frame, from the georeference node (latched) when not configured
        self.datum_from_topic: tuple[float, float, float] | None = None
        self.create_subscription("sensor_msgs/msg/NavSatFix", "map/datum", self.on_datum,
                                 QoS.transient_local())
        if cfg.map_publish_period_s > 0:
            self.create_timer(cfg.map_publish_period_s, self.publish_map)
        self._planes_published = 0  # mapper.planes_version last published
        if self.pub_planes is not None and cfg.planes_publish_period_s > 0:
            self.create_timer(cfg.planes_publish_period_s, self.publish_planes)
        # [stamp_ns, pose (geometry_msgs/Pose, converted to T_map_base on first use), cov]
        self.odom: deque[list[Any]] = deque()
        self._odom_ns: deque[int] = deque()  # the stamps of self.odom (bisected per cloud)
        self.pending: deque[tuple[int, Any]] = deque()
        self.saved: list[str] = []
        self.last_stamp_ns = 0
        from lidar_registration.map_checkpoint import MapCheckpointer

        self.checkpointer = MapCheckpointer(
            self, str(self.get_parameter("checkpoint_path").value),
            float(self.get_parameter("checkpoint_interval_s").value), cfg.output_dir)
        self.checkpointer.diagnostics()

    # ------------------------------------------------------------------ inputs
    def on_odom(self, msg: Any) -> None:
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        pose = msg.pose.pose
        # the checks of convert.pose_to_matrix (a zero or non-finite quaternion raises
        # there) and of a finite pose, without building the matrix: _prior converts the
        # (about two per cloud) poses it interpolates, not each of the ~5 per cloud
        q, p = pose.orientation, pose.position
        try:
            normalized_quat((q.x, q.y, q.z, q.w))
        except ValueError as exc:
            self.inputs.rejected(ODOM, "bad_quaternion", str(exc))
            return
        cov = np.asarray(msg.pose.covariance, float).reshape(6, 6)
        if not np.all(np.isfinite(np.array([p.x, p.y, p.z], dtype=float))):
            self.inputs.rejected(ODOM, "non_finite", "pose not finite")
            return
        if msg.header.frame_id.lstrip("/") != self.config.map_frame:
            self.inputs.rejected(ODOM, "wrong_frame", f"pose in {msg.header.frame_id!r}, "
                                 f"expected {self.config.map_frame!r}")
            return
        if self.odom and stamp <= self.odom[-1][0]:
            if stamp < self.odom[-1][0] - 1_000_000_000:
                self.odom.clear()  # time jumped back (bag loop): start again
                self._odom_ns.clear()
            else:
                self.inputs.rejected(ODOM, "stamp_not_increasing", f"stamp {stamp}")
                return
        self.odom.append([stamp, pose, cov])  # the pose becomes a 4x4 in _odom_T
        self._odom_ns.append(stamp)
        horizon = stamp - int(self.config.odometry_buffer_s * 1e9)
        while len(self.odom) > 2 and self.odom[0][0] < horizon:
            self.odom.popleft()
            self._odom_ns.popleft()
        self.inputs.used(ODOM)
        self._process_pending(stamp)

    def on_datum(self, msg: Any) -> None:
        lat, lon, h = float(msg.latitude), float(msg.longitude), float(msg.altitude)
        if not (np.isfinite(lat) and np.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
            self.inputs.rejected("map/datum", "bad_datum", f"lat {lat} lon {lon}")
            return
        if self.datum_from_topic is not None and \
                np.hypot(lat - self.datum_from_topic[0], lon - self.datum_from_topic[1]) > 1e-9:
            self.get_logger().warning("map/datum changed: the map frame moved; products use "
                                      "the newest datum")
        self.datum_from_topic = (lat, lon, h if np.isfinite(h) else 0.0)
        self.inputs.used("map/datum")

    def map_config_with_datum(self) -> MapBuildingConfig:
        """The config, with the datum from ``map/datum`` where the parameters leave it NaN."""
        cfg = self.config
        if self.datum_from_topic is not None and not np.isfinite(cfg.datum_lat_deg):
            import dataclasses

            lat, lon, h = self.datum_from_topic
            cfg = dataclasses.replace(cfg, datum_lat_deg=lat, datum_lon_deg=lon, datum_h_m=h)
        return cfg

    def on_points(self, msg: Any) -> None:
        try:
            pc2.validate_cloud(msg)
        except pc2.CloudError as exc:
            self.inputs.rejected(POINTS, exc.reason, exc.detail)
            return
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        if stamp == self.last_stamp_ns or any(s == stamp for s, _ in self.pending):
            self.inputs.rejected(POINTS, "duplicate_stamp", f"cloud at {stamp} ns received "
                                 "twice")
            return
        if self.config.input_mode == "sensor":
            self._register(msg, stamp)
            return
        self.pending.append((stamp, msg))
        self.inputs.deferred(POINTS)
        while len(self.pending) > MAX_PENDING:
            old, _ = self.pending.popleft()
            self.inputs.rejected(POINTS, "no_odometry", f"no odometry covering the cloud "
                                 f"at {old} ns")
        self._process_pending(self.odom[-1][0] if self.odom else stamp)

    def _process_pending(self, now_ns: int) -> None:
        while self.pending:
            stamp, msg = self.pending[0]
            covered = bool(self.odom) and self.odom[-1][0] >= stamp
            waited = now_ns - stamp > self.config.max_wait_s * 1e9
            if not covered and not waited:
                return
            self.pending.popleft()
            self._register(msg, stamp)

    def _prior(self, stamp: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Interpolated T_map_base (slerp + linear between the two odometry poses around
        ``stamp``) and the nearest covariance at ``stamp``."""
        ns = self._odom_ns
        if not ns or stamp < ns[0] or stamp > ns[-1] + int(0.2e9):
            return None
        if len(ns) == 1 or stamp >= ns[-1]:
            return self._odom_T(-1), self.odom[-1][2]
        j = max(1, bisect.bisect_left(ns, stamp))
        k = j if ns[j] - stamp < stamp - ns[j - 1] else j - 1  # nearest (earlier on a tie)
        pair = PoseTrajectory.from_matrices(np.array([ns[j - 1], ns[j]], np.int64),
                                            np.stack([self._odom_T(j - 1), self._odom_T(j)]))
        return pair.pose_T(stamp), self.odom[k][2]

    def _odom_T(self, i: int) -> np.ndarray:
        """The buffered odometry pose ``i`` as a 4x4 (converted once, on first use)."""
        entry = self.odom[i]
        if not isinstance(entry[1], np.ndarray):
            entry[1] = convert.pose_to_matrix(entry[1])
        return entry[1]

    def _register(self, msg: Any, stamp: int) -> None:
        cfg = self.config
        if cfg.input_mode == "sensor":
            arr = np.array(pc2.read_points(msg), copy=True).reshape(-1)
            xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
            T_bs = self.tf_buffer().lookup(cfg.base_frame, msg.header.frame_id)
            if T_bs is not None:
                xyz = xyz @ T_bs[:3, :3].T + T_bs[:3, 3]
            times = pc2.point_stamps_ns(msg, arr)
            frac = None
            if times.stamps_ns is not None and len(times.stamps_ns):
                t = times.stamps_ns.astype(np.float64)
                span = float(np.nanmax(t) - np.nanmin(t))
                frac = (t - np.nanmin(t)) / span if span > 0 else None
            rec = self.mapper.process(stamp, xyz, None, None, point_fractions=frac)
        else:
            xyz = _read_xyz_cols(msg)  # float64 copy, NaN rows dropped
            prior = self._prior(stamp)
            if prior is None:
                self.inputs.rejected(POINTS, "no_odometry",
                                     f"no odometry/georeferenced pose at {stamp} ns")
                return
            if msg.header.frame_id != cfg.map_frame:
                self.diagnostics.set("frame_warning", f"cloud in {msg.header.frame_id!r}, "
                                     f"expected {cfg.map_frame!r}")
            T_prior, cov = prior
            rec = self.mapper.process(stamp, xyz, T_prior, cov, finite=True)
        self.inputs.used(POINTS)
        self.last_stamp_ns = stamp
        self.pub_odom.publish(convert.make_odometry(
            rec.T_map_base, stamp, cfg.map_frame, cfg.base_frame, self.mapper.covariance_ros(),
            quat_xyzw=_rotation_of(rec.T_map_base[:3, :3]).as_quat()))
        if cfg.planes_publish_period_s == 0:
            self.publish_planes()
        self._diagnostics(rec)

    def _diagnostics(self, rec: Any) -> None:
        d = self.diagnostics
        worker_error = getattr(self.mapper.planar_map, "error", None)
        if worker_error:  # whatever the mapping mode (the level says the worse of the two)
            d.set("planes_worker", worker_error)
        d.set("mode", rec.mode)
        d.set("icp_fitness", round(rec.fitness, 4))
        d.set("inlier_rmse_m", round(rec.inlier_rmse_m, 4))
        d.set("q_a_m", round(rec.q_a_m, 5))
        d.set("q_r_rad", f"{rec.q_r_rad:.4g}")
        d.set("quality_regime", rec.quality_regime)
        d.set("correction_m", round(rec.correction_m, 4))
        d.set("correction_deg", round(rec.correction_deg, 4))
        d.set("degenerate", rec.degenerate)
        d.set("min_eig_translation", round(rec.min_eig_translation, 4))
        d.set("drift_sigma_m", round(rec.drift_sigma_m, 4))
        d.set("map_points", self.mapper.map.n_points)
        d.set("update_ms", round(rec.time_ms, 2))
        if rec.mode == "waiting":
            d.level(WARN, "waiting for the GNSS/INS attitude to converge: scan not mapped")
        elif rec.mode == "prediction":
            d.level(WARN, "ICP rejected: pose predicted")
        elif rec.degenerate:
            d.level(WARN, "degenerate geometry: prior kept along unconstrained directions")
        elif rec.gated:
            d.level(WARN, "map and GNSS disagree: correction clamped to the covariance gate")
        elif rec.mode == "lidar_odometry":
            d.level(WARN, "GNSS lost: LiDAR odometry")
        elif worker_error:
            d.level(WARN, "planar-map worker failed: planes computed in this process")
        else:
            d.level(OK, f"mapping ({rec.mode})")

    # ------------------------------------------------------------------ outputs
    def publish_map(self) -> None:
        """Publish the map (one point per voxel) and the keyframe path."""
        cfg = self.config
        if self.mapper.map.n_points == 0:
            return
        vm = self.mapper.map
        pts = vm.local_map(vm.origin, np.inf, max_per_voxel=cfg.map_publish_points_per_voxel)
        header = msgs.make_header(self.last_stamp_ns, cfg.map_frame)
        if np.abs(pts).max() < 1e5:
            cloud = pc2.create_cloud_xyz32(header, pts)
        else:  # UTM-sized coordinates: float64 fields keep mm precision
            arr = np.zeros(len(pts), [("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
            arr["x"], arr["y"], arr["z"] = pts.T
            cloud = pc2.create_cloud_from_array(header, arr)
        self.pub_map.publish(cloud)
        poses = [msgs.get_type("geometry_msgs/msg/PoseStamped")(
            header=msgs.make_header(t, cfg.map_frame), pose=convert.matrix_to_pose(T))
            for t, T in self.mapper.path]
        self.pub_path.publish(msgs.Path(header=header, poses=poses))

    def publish_planes(self) -> None:
        """Publish ``map/planes`` if the planar map changed since the last publication
        (on the ``planes_publish_period_s`` timer, or after every scan when it is 0)."""
        if self.pub_planes is None or self.mapper.planes_version == self._planes_published:
            return
        from lidar_registration.planes import planes_to_markers

        self._planes_published = self.mapper.planes_version
        self.pub_planes.publish(planes_to_markers(self.mapper.planar_map.planes,
                                                  self.config.map_frame, self.last_stamp_ns))

    def on_save_map(self, msg: Any) -> None:
        target = msg.data.strip() or self.config.output_dir
        if not target:
            self.inputs.rejected("save_map", "no_output_dir",
                                 "empty save_map request and no output_dir parameter")
            return
        if self.config.output_dir:  # requests stay inside the configured output directory
            from lidar_registration.paths import confined_path

            try:
                target = str(confined_path(self.config.output_dir, target))
            except ValueError as exc:
                self.inputs.rejected("save_map", "path_not_confined", str(exc))
                return
        try:
            self.finalize(Path(target))
        except OSError as exc:
            self.inputs.rejected("save_map", "write_failed", str(exc))
            return
        self.saved.append(target)
        self.inputs.used("save_map")

    def finalize(self, output_dir: Path) -> dict[str, str]:
        """Write the map products (LAS with CRS, PLY, PCD), planes, per-scan records."""
        self.checkpointer.save()  # no-op without checkpoint_path
        output_dir = Path(output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        crs = map_crs(self.map_config_with_datum())
        if crs is None:
            from lidar_registration.map_io import MapCRS

            self.get_logger().warning("map datum unknown (datum_* parameters NaN and nothing "
                                      "on map/datum): LAS written as local ENU at (0, 0, 0)")
            crs = MapCRS()
        # the map files are written by a thread while the rest is done here (the planes
        # wait for their worker to catch up; the final map and planes are published)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1, thread_name_prefix="map-files") as pool:
            saved = pool.submit(save_map, output_dir, self.mapper.points(), crs)
            out = self._finalize_rest(output_dir)
            out = {**saved.result(), **out}
        return out

    def _finalize_rest(self, output_dir: Path) -> dict[str, str]:
        """:meth:`finalize` besides the map files: planes, per-scan records, the mapped
        trajectory; the final map, path and planes published."""
        out: dict[str, str] = {}
        if self.mapper.planar_map is not None:
            (output_dir / "planes.json").write_text(json.dumps(self.mapper.planar_map.to_json()))
            out["planes"] = "planes.json"
        (output_dir / "map_scans.json").write_text(json.dumps(
            {"scans": [r.as_dict() for r in self.mapper.records],
             "summary": self.mapper.summary()}, default=_json_default))
        out["map_scans"] = "map_scans.json"
        rows = []
        recs = self.mapper.records
        # one Rotation for all poses (per matrix the same quaternion as one call each)
        quats = (Rotation.from_matrix(np.stack([r.T_map_base[:3, :3] for r in recs])).as_quat()
                 if recs else np.zeros((0, 4)))
        for r, q in zip(recs, quats, strict=True):
            rows.append(f"{r.stamp_ns * 1e-9:.9f} " + " ".join(
                f"{v:.6f}" for v in (*r.T_map_base[:3, 3], *q)))
        (output_dir / "trajectory_mapped.tum").write_text("\n".join(rows) + "\n")
        out["trajectory_mapped"] = "trajectory_mapped.tum"
        # the final map, path and planes on their (latched) topics: offline, the clouds
        # come in the georeference node's finalize, after the last timer
        self.publish_map()
        self.publish_planes()
        return out

    def summary(self) -> dict[str, Any]:
        """Mapper summary (scans, modes, fitness, outages with drift, map size)."""
        return self.mapper.summary()

    def destroy_node(self) -> None:
        self.mapper.close()  # the planar map's worker process, if any
        super().destroy_node()


def _read_xyz_cols(msg: Any) -> np.ndarray:
    """``pc2.read_xyz(msg)[0]`` (the same float64 values, NaN rows dropped) as the (N, 3)
    transpose of a (3, N) array: each coordinate is copied into a contiguous row, and
    the mapper's column-wise passes (centring, range, ...) run on contiguous rows.
    About 0.4 ms for a 120k-point HDL-64 cloud against 1.2 ms for ``read_xyz``; the
    cloud was validated on arrival (``on_points``)."""
    xyz = pc2.xyz_columns(pc2.read_points(msg, validate=False))
    ok = finite_rows(xyz)
    if not ok.all():
        xyz = np.compress(ok, xyz.T, axis=1).T
    return xyz


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def main(args: list[str] | None = None) -> None:
    """Entry point: ``lidar-registration node map_building`` / ``ros2 run``."""
    run_node(MapBuildingNode, args)


if __name__ == "__main__":
    main()
