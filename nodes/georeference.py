"""Node ``georeference``: GNSS/INS fusion and per-point direct georeferencing.

Subscribes ``points`` (PointCloud2, sensor QoS), ``imu/data``, ``gnss/fix``, ``gnss/vel``
(TwistWithCovarianceStamped, optional), ``odom`` (optional), ``/tf_static`` (mounting).
Publishes ``points/georeferenced`` (input fields kept, x/y/z float64 in the map frame,
``t_abs`` float64 s; same order and count, invalid points NaN), ``odometry/georeferenced``
(with covariance), TF ``map -> base_link`` and ``/diagnostics``.

Mounting source: the calibration section / ``calibration_file`` when it is set (not all
zero), otherwise ``/tf_static`` (base_link -> the cloud's frame, base_link -> the fix's
frame) when published, otherwise zeros (warned). The clock offset always comes from the
config.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
from collections import deque
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import msgs
from lidar_registration.geodesy import Datum, LocalFrame
from lidar_registration.georeference import (
    CalibrationConfig,
    GeoreferenceConfig,
    georeference_points,
    georeferenced_array,
)
from lidar_registration.gnss_ins import GnssInsFusion
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.msgs.convert import make_odometry
from lidar_registration.runtime import Node, QoS, run_node

__all__ = ["GeoreferenceNode", "main"]

#: IMU samples beyond these are rejected 'implausible' (docs/RELIABILITY.md, F1)
IMU_MAX_ACCEL_MPS2 = 16 * 9.80665
IMU_MAX_RATE_RADPS = 35.0
#: clouds whose per-point times span more than this are rejected 'sweep_too_long' (F7)
MAX_SWEEP_S = 1.0


class GeoreferenceNode(Node):
    """GNSS/INS fusion + georeferencing of every point at its own time."""

    CONFIG_CLASS = GeoreferenceConfig

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("georeference", **kwargs)
        cfg = self.declare_config(self.CONFIG_CLASS)
        self.cfg = cfg
        self.calib = cfg.effective_calibration()
        self._calib_from_config = self.calib != CalibrationConfig(
            lidar_clock_offset_s=self.calib.lidar_clock_offset_s,
            odom_scale=self.calib.odom_scale)
        fusion_cfg = cfg.fusion
        if cfg.offline_smoothing and not fusion_cfg.store_for_smoothing:
            fusion_cfg = dataclasses.replace(fusion_cfg, store_for_smoothing=True)
        self.fusion = GnssInsFusion(fusion_cfg, gnss_lever_arm_m=self.calib.gnss_lever_arm_m,
                                    odom_scale=self.calib.odom_scale)
        self.enu: LocalFrame | None = None
        self.out_frame: LocalFrame | None = None
        if cfg.datum_given:
            self._set_datum(Datum(cfg.datum_lat_deg, cfg.datum_lon_deg,
                                  0.0 if math.isnan(cfg.datum_h_m) else cfg.datum_h_m))
        self.mounting_source = "config" if self._calib_from_config else "none"
        self.T_base_lidar = self.calib.T_base_lidar
        self.gnss_lever_source = "config" if self._calib_from_config else "none"
        self.waiting: deque = deque()  # (cloud, t_min_ns, t_max_ns, received_now_ns)
        self.last_fix_status: int | None = None
        self._last_odom_pub_ns: int | None = None
        self._products: dict[str, list] = {"t": [], "p": [], "R": [], "sig": []}
        self.clouds_out = 0
        self.clouds_without_times = 0
        # offline mode: clouds are spooled (decoded point arrays, in memory up to
        # spool_memory_mb, then .npy files) and georeferenced in finalize() with the
        # RTS-smoothed trajectory (one publication per cloud, at the end of the run)
        self._spool_dir: Path | None = None
        self._spool: list[tuple] = []  # (header, arr | Path, stamps | Path, t_min, t_max)
        self._spool_bytes = 0

        self.pub_points = self.create_publisher("sensor_msgs/msg/PointCloud2",
                                                "points/georeferenced", QoS.default())
        self.pub_odom = self.create_publisher("nav_msgs/msg/Odometry", "odometry/georeferenced",
                                              QoS.default(50))
        # the datum of the map frame (WGS84 lat/lon/h of the ENU origin), latched, so that
        # map_building and users' nodes can reproject without sharing parameters
        self.pub_datum = self.create_publisher("sensor_msgs/msg/NavSatFix", "map/datum",
                                               QoS.transient_local())
        self._publish_datum()
        self.tf = self.tf_broadcaster() if cfg.publish_tf else None
        self.tf_buffer()  # subscribes /tf and /tf_static (mounting)
        self.create_subscription("sensor_msgs/msg/PointCloud2", "points", self.on_points,
                                 QoS.sensor_data())
        # deep queues for the small, fast inputs: a burst of cloud callbacks (> 1 s when
        # the CPU is short) must not overwrite IMU samples (5 s at 200 Hz, ~0.3 MB)
        self.create_subscription("sensor_msgs/msg/Imu", "imu/data", self.on_imu,
                                 QoS.sensor_data(1000))
        self.create_subscription("sensor_msgs/msg/NavSatFix", "gnss/fix", self.on_fix,
                                 QoS.sensor_data(50))
        self.create_subscription("geometry_msgs/msg/TwistWithCovarianceStamped", "gnss/vel",
                                 self.on_vel, QoS.sensor_data(50))
        self.create_subscription("nav_msgs/msg/Odometry", "odom", self.on_odom,
                                 QoS.sensor_data(250))
        self.create_timer(0.5, self.on_timer)

    # ------------------------------------------------------------------ frames
    def _set_datum(self, datum: Datum) -> None:
        self.enu = LocalFrame(datum, "enu")
        self.out_frame = (LocalFrame(datum, "utm", self.cfg.utm_epsg)
                          if self.cfg.map_projection == "utm" else self.enu)
        if hasattr(self, "pub_datum"):
            self._publish_datum()

    def _publish_datum(self) -> None:
        """``map/datum``: NavSatFix at the datum, frame_id the map frame (covariance unknown:
        a definition, not a measurement)."""
        if self.enu is None:
            return
        d = self.enu.datum
        self.pub_datum.publish(msgs.NavSatFix(
            header=msgs.make_header(self.get_clock().now_ns(), self.cfg.map_frame),
            status=msgs.NavSatStatus(status=0, service=1),
            latitude=float(d.lat_deg), longitude=float(d.lon_deg), altitude=float(d.h_m),
            position_covariance=np.zeros(9), position_covariance_type=0))
        self.get_logger().info(f"map frame: {self.out_frame.header_line()}")

    def _to_output(self, xyz_enu: np.ndarray) -> np.ndarray:
        if self.out_frame is self.enu:
            return xyz_enu
        return self.enu.convert_to(self.out_frame, xyz_enu)

    def _mounting(self, lidar_frame: str) -> None:
        if self._calib_from_config or not self.cfg.use_tf_static:
            return
        T = self.tf_buffer().lookup(self.cfg.base_frame, lidar_frame)
        if T is not None:
            if self.mounting_source != "tf_static":
                self.get_logger().info(f"mounting {self.cfg.base_frame}->{lidar_frame} "
                                       "from /tf_static")
            self.T_base_lidar = T
            self.mounting_source = "tf_static"
        elif self.mounting_source == "none":
            self.get_logger().warning("no calibration and no /tf_static mounting for "
                                      f"'{lidar_frame}': identity used",
                                      throttle_duration_sec=30.0)

    def _gnss_lever(self, frame_id: str) -> np.ndarray:
        if self._calib_from_config or not self.cfg.use_tf_static or not frame_id:
            return np.asarray(self.calib.gnss_lever_arm_m, float)
        T = self.tf_buffer().lookup(self.cfg.base_frame, frame_id)
        if T is None:
            return np.asarray(self.calib.gnss_lever_arm_m, float)
        self.gnss_lever_source = "tf_static"
        return T[:3, 3].copy()

    # ------------------------------------------------------------------ inputs
    def on_imu(self, msg: Any) -> None:
        stamp = msgs.stamp_to_ns(msg.header.stamp)
        a, w = msg.linear_acceleration, msg.angular_velocity
        v = np.array([a.x, a.y, a.z, w.x, w.y, w.z], float)
        if np.all(np.isfinite(v)) and (np.abs(v[:3]).max() > IMU_MAX_ACCEL_MPS2
                                       or np.abs(v[3:]).max() > IMU_MAX_RATE_RADPS):
            # beyond any IMU's range (16 g, 2000 deg/s): one such sample wrecks the filter
            self.inputs.rejected("imu/data", "implausible",
                                 f"|a| {np.abs(v[:3]).max():.3g} m/s^2, |w| "
                                 f"{np.abs(v[3:]).max():.3g} rad/s")
            return
        rej = self.fusion.add_imu(stamp, [a.x, a.y, a.z], [w.x, w.y, w.z])
        if rej is not None:
            self.inputs.rejected("imu/data", rej.reason, rej.detail)
            return
        self.inputs.used("imu/data")
        self._settle_measurements()
        if self.fusion.initialised:
            if not self.cfg.offline_smoothing:  # offline: the smoothed odometry, in finalize
                self._publish_odometry()
            self._drain_waiting()

    _TOPIC_OF = {"fix": "gnss/fix", "vel": "gnss/vel", "odom": "odom", "zupt": "odom"}

    def _account(self, topic: str, rej: Any) -> None:
        """used / rejected / deferred (queued in the fusion until the IMU reaches it)."""
        if rej is not None:
            self.inputs.rejected(topic, rej.reason, rej.detail)
        elif self.fusion.last_submit_pending:
            self.inputs.deferred(topic)
        else:
            self.inputs.used(topic)

    def _settle_measurements(self) -> None:
        resolved, self.fusion.resolved = self.fusion.resolved, []
        for kind, rej in resolved:
            topic = self._TOPIC_OF[kind]
            if rej is None:
                self.inputs.used(topic)
            else:
                self.inputs.rejected(topic, rej.reason, rej.detail)

    def on_fix(self, msg: Any) -> None:
        status = int(msg.status.status)
        self.last_fix_status = status
        if status < 0:
            self.inputs.rejected("gnss/fix", "no_fix", f"status {status}")
            return
        lat, lon, alt = float(msg.latitude), float(msg.longitude), float(msg.altitude)
        if not (math.isfinite(lat) and math.isfinite(lon)):
            self.inputs.rejected("gnss/fix", "non_finite", "latitude/longitude NaN")
            return
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 360.0):
            self.inputs.rejected("gnss/fix", "out_of_range", f"lat {lat}, lon {lon}")
            return
        if self.enu is None:
            self._set_datum(Datum(lat, lon, alt if math.isfinite(alt) else 0.0))
        enu = self.enu.to_map(lat, lon, alt if math.isfinite(alt) else 0.0)
        if not math.isfinite(alt):
            enu = np.array([enu[0], enu[1], np.nan])
        cov = np.asarray(msg.position_covariance, float)
        rej = self.fusion.add_fix(msgs.stamp_to_ns(msg.header.stamp), enu, cov, status,
                                  int(msg.position_covariance_type),
                                  self._gnss_lever(msg.header.frame_id))
        self._account("gnss/fix", rej)

    def on_vel(self, msg: Any) -> None:
        if not self.cfg.fusion.use_gnss_velocity:
            self.inputs.rejected("gnss/vel", "disabled", "fusion.use_gnss_velocity is false")
            return
        v = msg.twist.twist.linear
        cov = np.asarray(msg.twist.covariance, float).reshape(6, 6)[:3, :3]
        rej = self.fusion.add_velocity(msgs.stamp_to_ns(msg.header.stamp), [v.x, v.y, v.z],
                                       cov)
        self._account("gnss/vel", rej)

    def on_odom(self, msg: Any) -> None:
        var = float(np.asarray(msg.twist.covariance, float)[0])
        rej = self.fusion.add_odometry(msgs.stamp_to_ns(msg.header.stamp),
                                       float(msg.twist.twist.linear.x), var)
        self._account("odom", rej)

    def on_points(self, msg: Any) -> None:
        try:
            pc2.validate_cloud(msg)
        except pc2.CloudError as exc:
            self.inputs.rejected("points", exc.reason, exc.detail)
            return
        arr = pc2.copy_points(pc2.read_points(msg)).reshape(-1)
        times = pc2.point_stamps_ns(msg, arr)
        header_ns = msgs.stamp_to_ns(msg.header.stamp)
        if times.stamps_ns is None:
            # no per-point time field: every point gets the header stamp (said, counted)
            self.clouds_without_times += 1
            self.get_logger().warning("cloud without a per-point time field: header stamp "
                                      "used for every point", throttle_duration_sec=30.0)
            stamps = np.full(len(arr), header_ns, np.int64)
        else:
            stamps = np.where(times.valid, times.stamps_ns, header_ns).astype(np.int64)
        off = int(round(self.calib.lidar_clock_offset_s * 1e9))
        t_min, t_max = (int(stamps.min()) + off, int(stamps.max()) + off) if len(stamps) \
            else (header_ns + off, header_ns + off)
        if t_max - t_min > MAX_SWEEP_S * 1e9:  # said now, not after max_wait_s
            self.inputs.rejected("points", "sweep_too_long", f"per-point times span "
                                 f"{(t_max - t_min) * 1e-9:.3f} s > {MAX_SWEEP_S} s")
            return
        item = (msg, arr, stamps, t_min, t_max, self.get_clock().now_ns())
        if self.cfg.offline_smoothing:
            self._spool_cloud(msg, arr, stamps, t_min, t_max)
            self.inputs.deferred("points")
            return
        if self._ready(item):
            self._georeference(item)
            return
        if self.cfg.max_waiting_clouds == 0:
            self.inputs.rejected("points", "no_trajectory",
                                 f"cloud at {header_ns} beyond the trajectory")
            return
        if len(self.waiting) >= self.cfg.max_waiting_clouds:
            old = self.waiting.popleft()
            self.inputs.rejected("points", "queue_full",
                                 f"cloud at {msgs.stamp_to_ns(old[0].header.stamp)} dropped: "
                                 f"{self.cfg.max_waiting_clouds} clouds waiting")
        self.waiting.append(item)
        self.inputs.deferred("points")

    # ------------------------------------------------------------------ processing
    def _ready(self, item: tuple) -> bool:
        f = self.fusion
        return f.initialised and f.t_ns is not None and f.t_ns >= item[4]

    def _drain_waiting(self) -> None:
        while self.waiting and self._ready(self.waiting[0]):
            self._georeference(self.waiting.popleft())
        now = self.get_clock().now_ns()
        limit = int(self.cfg.max_wait_s * 1e9)
        while self.waiting and now - self.waiting[0][5] > limit and \
                not self._ready(self.waiting[0]):
            item = self.waiting.popleft()
            why = "fusion not initialised" if not self.fusion.initialised else \
                "trajectory did not reach the cloud"
            self.inputs.rejected("points", "no_trajectory",
                                 f"cloud at {msgs.stamp_to_ns(item[0].header.stamp)} waited "
                                 f"{(now - item[5]) * 1e-9:.1f} s: {why}")

    def _georeference(self, item: tuple, nav_all: Any = None) -> None:
        msg, arr, stamps, t_min, t_max, _ = item
        self._mounting(msg.header.frame_id)
        nav_all = self.fusion.trajectory() if nav_all is None else nav_all
        start = int(nav_all.stamps_ns[0]) if len(nav_all) else None
        if start is None or t_max < start:
            self.inputs.rejected("points", "before_trajectory",
                                 f"cloud ends {t_max} before the trajectory start {start}")
            return
        if t_min > int(nav_all.stamps_ns[-1]):
            self.inputs.rejected("points", "no_trajectory",
                                 f"cloud starts {t_min} after the trajectory end")
            return
        nav = nav_all.slice_ns(t_min, t_max)
        traj = nav.pose_trajectory()
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        pts_enu, valid = georeference_points(traj, xyz, stamps, self.T_base_lidar,
                                             self.calib.lidar_clock_offset_s, self.cfg.slice_s)
        pts = self._to_output(pts_enu) if valid.any() else pts_enu
        out = georeferenced_array(arr, pts, stamps)
        header = msgs.make_header(msgs.stamp_to_ns(msg.header.stamp), self.cfg.map_frame)
        self.pub_points.publish(pc2.create_cloud_from_array(header, out, is_dense=False))
        self.clouds_out += 1
        self.inputs.used("points")

    def _publish_odometry(self) -> None:
        f = self.fusion
        t = f.t_ns
        rate = self.cfg.odometry_rate_hz
        if rate > 0 and self._last_odom_pub_ns is not None and \
                t - self._last_odom_pub_ns < int(1e9 / rate) - 1000:
            return
        self._last_odom_pub_ns = t
        T = np.eye(4)
        T[:3, :3] = f.R
        T[:3, 3] = self._to_output(f.p)
        if self.out_frame is not self.enu:  # grid convergence: rotate attitude into UTM grid
            d = self._to_output(f.p + np.array([0.0, 1.0, 0.0])) - T[:3, 3]
            gamma = math.atan2(-d[0], d[1])
            c, s = math.cos(gamma), math.sin(gamma)
            T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ f.R
        P = f.covariance
        idx = [0, 1, 2, 6, 7, 8]
        cov = self._floor_covariance(P[np.ix_(idx, idx)])
        w = (f._last_imu[2] - f.bg) if f._last_imu is not None else np.zeros(3)
        tw_cov = np.zeros((6, 6))
        tw_cov[:3, :3] = f.R.T @ P[3:6, 3:6] @ f.R
        tw_cov[3:, 3:] = np.eye(3) * f.cfg.gyro_noise ** 2
        self._emit_odometry(t, T, cov, f.R.T @ f.v, w, tw_cov)
        pr = self._products
        pr["t"].append(t)
        pr["p"].append(T[:3, 3].copy())
        pr["R"].append(T[:3, :3].copy())
        pr["sig"].append(np.sqrt(np.maximum(np.diag(cov), 0.0)))

    def _floor_covariance(self, cov6: np.ndarray) -> np.ndarray:
        """The published pose covariance, its position block not below the last fix's
        covariance: correlated GNSS errors do not average out, so consumers (map_building's
        gate) must not be told the position is better known than one fix."""
        cov = np.array(cov6, dtype=float)
        last = self.fusion.last_fix_cov
        if self.cfg.fix_covariance_floor and last is not None:
            d = np.diag(cov)[:3]
            cov[:3, :3] += np.diag(np.maximum(np.diag(last) - d, 0.0))
        return cov

    def _emit_odometry(self, t: int, T: np.ndarray, cov: np.ndarray, lin: np.ndarray,
                       ang: np.ndarray, tw_cov: np.ndarray,
                       quat_xyzw: np.ndarray | None = None) -> None:
        if quat_xyzw is None:
            quat_xyzw = Rotation.from_matrix(T[:3, :3]).as_quat()  # once for both messages
        odo = make_odometry(T, t, self.cfg.map_frame, self.cfg.base_frame, cov,
                            twist_linear=lin, twist_angular=ang, twist_cov6=tw_cov,
                            quat_xyzw=quat_xyzw)
        self.pub_odom.publish(odo)
        if self.tf is not None:
            self.tf.send(T, self.cfg.map_frame, self.cfg.base_frame, t, quat_xyzw)

    def _publish_smoothed_until(self, nav: Any, until_ns: int) -> None:
        """Offline mode: publish the smoothed odometry (and TF) up to ``until_ns``, at
        ``odometry_rate_hz``, so downstream nodes see it before each cloud it covers."""
        period = int(1e9 / self.cfg.odometry_rate_hz) if self.cfg.odometry_rate_hz > 0 else 0
        i = self._smoothed_idx
        n = len(nav)
        if self._smoothed_quat is None:  # the whole trajectory's quaternions in one call
            self._smoothed_quat = Rotation.from_matrix(nav.R_map_base).as_quat()
        while i < n and nav.stamps_ns[i] <= until_ns:
            t = int(nav.stamps_ns[i])
            if self._smoothed_last_ns is None or t - self._smoothed_last_ns >= period - 1000:
                self._smoothed_last_ns = t
                R = nav.R_map_base[i]
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = self._to_output(nav.positions[i])
                if nav.cov_pose is not None:
                    cov = self._floor_covariance(nav.cov_pose[i])
                else:
                    cov = self._floor_covariance(np.diag(np.asarray(nav.sigmas[i], float) ** 2))
                self._emit_odometry(t, T, cov, R.T @ nav.velocities[i], np.zeros(3),
                                    np.zeros((6, 6)), self._smoothed_quat[i])
            i += 1
        self._smoothed_idx = i

    # ------------------------------------------------------------------ timer / diagnostics
    def on_timer(self) -> None:
        self._drain_waiting()

    def update_diagnostics(self) -> None:
        f = self.fusion
        d = self.diagnostics
        d.set("initialised", f.initialised)
        d.set("fix_status", self.last_fix_status)
        age = f.outage_age_s()
        d.set("outage_age_s", round(age, 2) if math.isfinite(age) else "inf")
        d.set("in_outage", f.in_outage)
        P = f.covariance
        d.set("position_sigma_m", round(float(math.sqrt(max(np.trace(P[:3, :3]), 0.0))), 4))
        d.set("yaw_sigma_deg", round(math.degrees(math.sqrt(max(P[8, 8], 0.0))), 4))
        d.set("clouds_waiting", len(self.waiting))
        d.set("imu_gaps", f.stats.get("imu_gap", 0))
        d.set("fix_covariance_defaulted", f.stats.get("fix_covariance_defaulted", 0))
        rej = self.inputs.as_dict().get("points", {})
        d.set("clouds_rejected", rej.get("rejected", 0))
        d.set("clouds_rejected_by_reason", rej.get("rejected_by_reason", {}))
        d.set("clouds_published", self.clouds_out)
        d.set("mounting_source", self.mounting_source)
        if self.out_frame is not None:
            d.set("map_frame", self.out_frame.header_line())
        if f.rejoin_jumps:
            d.set("last_rejoin_jump_m", round(f.rejoin_jumps[-1]["jump_m"], 3))
        if not f.initialised:
            d.level(1, "GNSS/INS not initialised (waiting for IMU, fix and heading)")
        elif f.in_outage:
            d.level(1, f"GNSS outage for {age:.1f} s: dead reckoning")
        else:
            d.level(0, "ok")

    def summary(self) -> dict[str, Any]:
        f = self.fusion
        res = np.array([r[1:] for r in f.fix_residuals]) if f.fix_residuals else np.zeros((0, 3))
        out = {"initialised": f.initialised, "init": f.init_info,
               "map_frame": self.out_frame.describe() if self.out_frame else None,
               "mounting_source": self.mounting_source,
               "gnss_lever_source": self.gnss_lever_source,
               "calibration": self.calib.as_dict(), "clouds_published": self.clouds_out,
               "clouds_without_point_times": self.clouds_without_times,
               "outages_ns": f.outages, "rejoin_jumps": f.rejoin_jumps,
               "fusion_stats": dict(f.stats)}
        if len(res):
            h = np.hypot(res[:, 0], res[:, 1])
            out["fix_innovation_rms_m"] = {
                "east": float(np.sqrt(np.nanmean(res[:, 0] ** 2))),
                "north": float(np.sqrt(np.nanmean(res[:, 1] ** 2))),
                "up": float(np.sqrt(np.nanmean(res[:, 2] ** 2))),
                "horizontal_p95": float(np.percentile(h, 95))}
        return out

    # ------------------------------------------------------------------ products
    def finalize(self, output_dir: Path) -> dict[str, str]:
        """Write ``trajectory.tum`` and ``trajectory.csv`` (map frame / WGS84, datum header)."""
        from lidar_registration.georeference_products import write_trajectory_products

        output_dir = Path(output_dir)
        self._settle_measurements()
        for kind, m in [(m.kind, m) for m in self.fusion._pending if m.deferred]:
            self.inputs.rejected(self._TOPIC_OF[kind], "no_imu",
                                 f"{kind} at {m.stamp_ns} still waiting for IMU at the end")
        self.fusion._pending = [m for m in self.fusion._pending if not m.deferred]
        for item in list(self.waiting):
            self.inputs.rejected("points", "no_trajectory",
                                 f"cloud at {msgs.stamp_to_ns(item[0].header.stamp)} still "
                                 "waiting at the end of the run")
        self.waiting.clear()
        smoothed = None
        if self.cfg.offline_smoothing and self.fusion.initialised:
            smoothed = self.fusion.smooth()
        self._georeference_spool(smoothed)
        if self.out_frame is None or not self.fusion.initialised:
            return {}
        if smoothed is not None:
            nav = smoothed
            stamps, pos, Rm, sig = nav.stamps_ns, self._to_output(nav.positions), \
                nav.R_map_base, nav.sigmas
            source = "rts_smoothed"
        else:
            pr = self._products
            if not pr["t"]:
                return {}
            stamps, pos, Rm, sig = (np.asarray(pr["t"], np.int64), np.asarray(pr["p"]),
                                    np.asarray(pr["R"]), np.asarray(pr["sig"]))
            source = "filtered"
        return write_trajectory_products(output_dir, self.out_frame, stamps, pos, Rm, sig,
                                         source)


    def _spool_cloud(self, msg: Any, arr: np.ndarray, stamps: np.ndarray, t_min: int,
                     t_max: int) -> None:
        """Offline mode: keep a cloud for finalize(): the decoded arrays (only the header of
        the message), in memory up to ``spool_memory_mb``, beyond it as .npy files."""
        header = msgs.make_header(msgs.stamp_to_ns(msg.header.stamp), msg.header.frame_id)
        size = arr.nbytes + stamps.nbytes
        if self._spool_bytes + size <= self.cfg.spool_memory_mb * 1e6:
            self._spool_bytes += size
            self._spool.append((header, arr, stamps, t_min, t_max))
            return
        if self._spool_dir is None:
            self._spool_dir = Path(tempfile.mkdtemp(prefix="georef_spool_"))
        base = self._spool_dir / f"{len(self._spool):07d}"
        pa, ps = base.with_suffix(".pts.npy"), base.with_suffix(".t.npy")
        np.save(pa, arr, allow_pickle=False)
        np.save(ps, stamps, allow_pickle=False)
        self._spool.append((header, pa, ps, t_min, t_max))

    def _georeference_spool(self, smoothed: Any) -> None:
        """Offline mode: georeference every spooled cloud with the smoothed trajectory."""
        spool, self._spool = self._spool, []
        self._spool_bytes = 0
        self._smoothed_idx = 0
        self._smoothed_last_ns: int | None = None
        self._smoothed_quat: np.ndarray | None = None
        try:
            for header, arr, stamps, t_min, t_max in spool:
                if smoothed is None:
                    self.inputs.rejected("points", "no_trajectory",
                                         f"cloud at {msgs.stamp_to_ns(header.stamp)}: the "
                                         "fusion never initialised")
                    continue
                if isinstance(arr, Path):
                    arr_path, arr = arr, np.load(arr, allow_pickle=False)
                    stamps_path, stamps = stamps, np.load(stamps, allow_pickle=False)
                    arr_path.unlink()
                    stamps_path.unlink()
                self._publish_smoothed_until(smoothed, t_max + 200_000_000)
                self._georeference((SimpleNamespace(header=header), arr, stamps, t_min, t_max,
                                    0), smoothed)
            if smoothed is not None and len(smoothed):
                self._publish_smoothed_until(smoothed, int(smoothed.stamps_ns[-1]))
        finally:
            if self._spool_dir is not None:
                shutil.rmtree(self._spool_dir, ignore_errors=True)
                self._spool_dir = None

    def destroy_node(self) -> None:
        if self._spool_dir is not None:
            shutil.rmtree(self._spool_dir, ignore_errors=True)
            self._spool_dir = None
        super().destroy_node()


NODE_CLASS = GeoreferenceNode


def main(args: list[str] | None = None) -> None:
    """``ros2 run lidar_registration georeference``."""
    run_node(GeoreferenceNode, args)


if __name__ == "__main__":
    main()
