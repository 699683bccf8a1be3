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
import gc
import logging
import math
import mmap
import os
import shutil
import struct
import sys
import tempfile
import traceback
from collections import deque
from pathlib import Path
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
    georeferenced_dtype,
)
from lidar_registration.gnss_ins import GnssInsFusion
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.msgs.convert import make_odometry
from lidar_registration.runtime import Node, QoS, run_node

__all__ = ["GeoreferenceNode", "main"]

log = logging.getLogger(__name__)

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

    def _tf_mounting(self, lidar_frame: str) -> np.ndarray | None:
        """T_base_lidar from /tf_static when the mounting comes from there (None: it does
        not, or no transform yet)."""
        if self._calib_from_config or not self.cfg.use_tf_static:
            return None
        return self.tf_buffer().lookup(self.cfg.base_frame, lidar_frame)

    def _mounting(self, lidar_frame: str) -> None:
        if self._calib_from_config or not self.cfg.use_tf_static:
            return
        T = self._tf_mounting(lidar_frame)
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
        acc = [float(a.x), float(a.y), float(a.z)]
        gyr = [float(w.x), float(w.y), float(w.z)]
        if all(map(math.isfinite, acc)) and all(map(math.isfinite, gyr)):
            a_max, w_max = max(map(abs, acc)), max(map(abs, gyr))
            if a_max > IMU_MAX_ACCEL_MPS2 or w_max > IMU_MAX_RATE_RADPS:
                # beyond any IMU's range (16 g, 2000 deg/s): one such sample wrecks the
                # filter
                self.inputs.rejected("imu/data", "implausible",
                                     f"|a| {a_max:.3g} m/s^2, |w| {w_max:.3g} rad/s")
                return
        rej = self.fusion.add_imu(stamp, acc, gyr)
        if rej is not None:
            self.inputs.rejected("imu/data", rej.reason, rej.detail)
            return
        self.inputs.used("imu/data")
        if self.fusion.resolved:
            self._settle_measurements()
        if self.fusion.initialised:
            if not self.cfg.offline_smoothing:  # offline: the smoothed odometry, in finalize
                self._publish_odometry()
            if self.waiting:  # (offline: never; the timer drains the rest)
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
        arr = pc2.read_points(msg).reshape(-1)
        if not _immutable_buffer(arr):  # a view of bytes nobody can change is kept as is
            arr = pc2.copy_points(arr)
        times = pc2.point_stamps_ns(msg, arr)
        header_ns = msgs.stamp_to_ns(msg.header.stamp)
        if times.stamps_ns is None:
            # no per-point time field: every point gets the header stamp (said, counted)
            self.clouds_without_times += 1
            self.get_logger().warning("cloud without a per-point time field: header stamp "
                                      "used for every point", throttle_duration_sec=30.0)
            stamps = np.full(len(arr), header_ns, np.int64)
        elif times.stamps_ns.dtype == np.int64 and times.valid.all():
            stamps = times.stamps_ns  # a new array of its own: no where / copy needed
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
        if not self._covered(nav_all, t_min, t_max, reject=True):
            return
        pts_enu, valid = _cloud_points(nav_all, arr, stamps, t_min, t_max, self.T_base_lidar,
                                       self.calib.lidar_clock_offset_s, self.cfg.slice_s)
        self._publish_cloud(msgs.stamp_to_ns(msg.header.stamp),
                            self._output_array(arr, stamps, pts_enu, valid))

    def _covered(self, nav_all: Any, t_min: int, t_max: int, reject: bool) -> bool:
        """Does the trajectory reach the cloud's time span? (``reject``: say why not)."""
        start = int(nav_all.stamps_ns[0]) if len(nav_all) else None
        if start is None or t_max < start:
            if reject:
                self.inputs.rejected("points", "before_trajectory",
                                     f"cloud ends {t_max} before the trajectory start {start}")
            return False
        if t_min > int(nav_all.stamps_ns[-1]):
            if reject:
                self.inputs.rejected("points", "no_trajectory",
                                     f"cloud starts {t_min} after the trajectory end")
            return False
        return True

    def _output_array(self, arr: np.ndarray, stamps: np.ndarray, pts_enu: np.ndarray,
                      valid: np.ndarray) -> np.ndarray:
        pts = self._to_output(pts_enu) if valid.any() else pts_enu
        return georeferenced_array(arr, pts, stamps)

    def _publish_cloud(self, stamp_ns: int, out: np.ndarray) -> None:
        header = msgs.make_header(stamp_ns, self.cfg.map_frame)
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
        return self._floor_covariances(np.asarray(cov6, dtype=float)[None])[0]

    def _floor_covariances(self, cov6s: np.ndarray) -> np.ndarray:
        """:meth:`_floor_covariance` of every ``(n, 6, 6)`` covariance at once."""
        cov = np.array(cov6s, dtype=float)
        last = self.fusion.last_fix_cov
        if self.cfg.fix_covariance_floor and last is not None and len(cov):
            i3 = np.arange(3)
            add = np.zeros((len(cov), 3, 3))
            add[:, i3, i3] = np.maximum(np.diag(last) - cov[:, i3, i3], 0.0)
            cov[:, :3, :3] += add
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
        ``odometry_rate_hz``, so downstream nodes see it before each cloud it covers.

        What the messages carry is computed once for the whole trajectory (the first call,
        :meth:`_smoothed_batch`): quaternions, floored covariances, body velocities."""
        period = int(1e9 / self.cfg.odometry_rate_hz) if self.cfg.odometry_rate_hz > 0 else 0
        i = self._smoothed_idx
        n = len(nav)
        if self._smoothed_quat is None:
            self._smoothed_batch(nav)
        quat, cov, lin = self._smoothed_quat, self._smoothed_cov, self._smoothed_lin
        stamps = nav.stamps_ns
        zeros3, zeros66 = np.zeros(3), np.zeros((6, 6))
        enu = self._enu_out
        backdated = self.context.backdated
        last = self._smoothed_last_ns
        while i < n and stamps[i] <= until_ns:
            t = int(stamps[i])
            if last is None or t - last >= period - 1000:
                last = self._smoothed_last_ns = t
                T = np.eye(4)
                T[:3, :3] = nav.R_map_base[i]
                T[:3, 3] = nav.positions[i] if enu else self._to_output(nav.positions[i])
                with backdated(t):  # recorded at its own time
                    self._emit_odometry(t, T, cov[i], lin[i], zeros3, zeros66, quat[i])
            i += 1
        self._smoothed_idx = i

    def _smoothed_batch(self, nav: Any) -> None:
        """The smoothed trajectory's quaternions, floored pose covariances and body-frame
        velocities ``R^T v``, each in one batched call (the same values as per message)."""
        self._smoothed_quat = Rotation.from_matrix(nav.R_map_base).as_quat()
        if nav.cov_pose is not None:
            cov = nav.cov_pose
        else:
            i6 = np.arange(6)
            cov = np.zeros((len(nav), 6, 6))
            cov[:, i6, i6] = np.asarray(nav.sigmas, float) ** 2
        self._smoothed_cov = self._floor_covariances(cov)
        self._smoothed_lin = np.matmul(np.swapaxes(nav.R_map_base, 1, 2),
                                       nav.velocities[:, :, None])[:, :, 0]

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
        """Offline mode: georeference every spooled cloud with the smoothed trajectory.

        With ``finalize_worker`` the clouds the trajectory covers are georeferenced ahead
        in a forked worker (:class:`_AheadWorker`) while this process publishes the
        smoothed odometry and the clouds in the same order as without it (and its
        subscribers, map_building, work on them): the same bytes, less work here."""
        spool, self._spool = self._spool, []
        self._spool_bytes = 0
        self._smoothed_idx = 0
        self._smoothed_last_ns: int | None = None
        self._smoothed_quat: np.ndarray | None = None
        self._smoothed_cov: np.ndarray | None = None
        self._smoothed_lin: np.ndarray | None = None
        worker = None
        try:
            if smoothed is not None and self.cfg.finalize_worker and len(spool) >= 4:
                worker = self._start_worker(spool, smoothed)
            for k, (header, arr, stamps, t_min, t_max) in enumerate(spool):
                if smoothed is None:
                    self.inputs.rejected("points", "no_trajectory",
                                         f"cloud at {msgs.stamp_to_ns(header.stamp)}: the "
                                         "fusion never initialised")
                    continue
                self._publish_smoothed_until(smoothed, t_max + 200_000_000)
                self._mounting(header.frame_id)
                if not self._covered(smoothed, t_min, t_max, reject=True):
                    continue
                got = worker.take(k) if worker is not None else None
                if got is not None and not np.array_equal(got[0], self.T_base_lidar):
                    got = None  # the mounting changed since the worker started: redo here
                if isinstance(arr, Path):
                    arr_path, stamps_path = arr, stamps
                    if got is None or not self._enu_out:
                        arr = np.load(arr_path, allow_pickle=False)
                        stamps = np.load(stamps_path, allow_pickle=False)
                    arr_path.unlink()
                    stamps_path.unlink()
                if got is None:
                    pts_enu, valid = _cloud_points(smoothed, arr, stamps, t_min, t_max,
                                                   self.T_base_lidar,
                                                   self.calib.lidar_clock_offset_s,
                                                   self.cfg.slice_s)
                    out = self._output_array(arr, stamps, pts_enu, valid)
                elif self._enu_out:
                    out = got[1][0]
                else:
                    out = self._output_array(arr, stamps, got[1][0], got[1][1])
                stamp_ns = msgs.stamp_to_ns(header.stamp)
                # at the cloud's own time (its subscribers' work and publications too):
                # output.mcap's timeline then shows it with its input
                with self.context.backdated(stamp_ns):
                    self._publish_cloud(stamp_ns, out)
            if smoothed is not None and len(smoothed):
                self._publish_smoothed_until(smoothed, int(smoothed.stamps_ns[-1]))
        finally:
            if worker is not None:
                worker.close()
                log.info("georeference: %d of %d clouds georeferenced by the finalize worker",
                         worker.used, len(worker.keys))
            if self._spool_dir is not None:
                shutil.rmtree(self._spool_dir, ignore_errors=True)
                self._spool_dir = None

    @property
    def _enu_out(self) -> bool:
        return self.out_frame is self.enu

    def _start_worker(self, spool: list, smoothed: Any) -> _AheadWorker | None:
        """Fork the worker for the spooled clouds the smoothed trajectory covers, each with
        the mounting this process will have when it gets there (the /tf_static lookups
        of :meth:`_mounting`, without its side effects; checked again at each cloud)."""
        T = self.T_base_lidar
        jobs: dict[int, tuple] = {}
        frames: dict[str, np.ndarray | None] = {}
        for k, (header, arr, stamps, t_min, t_max) in enumerate(spool):
            fid = header.frame_id
            if fid not in frames:
                frames[fid] = self._tf_mounting(fid)
            if frames[fid] is not None:
                T = frames[fid]
            if not self._covered(smoothed, t_min, t_max, reject=False):
                continue
            if isinstance(arr, Path):  # the .npy header only
                head = np.load(arr, mmap_mode="r", allow_pickle=False)
                n, dtype = len(head), head.dtype
                del head
            else:
                n, dtype = len(arr), arr.dtype
            # ENU: the worker makes the output records; else the ENU points and their
            # validity (the map projection stays here: the worker runs numpy code only)
            nbytes = n * georeferenced_dtype(dtype).itemsize if self._enu_out else \
                n * 24 + -(-n // 8) * 8
            jobs[k] = (arr, stamps, t_min, t_max, T, nbytes)
        if len(jobs) < 4:
            return None
        offset, slice_s, enu = self.calib.lidar_clock_offset_s, self.cfg.slice_s, \
            self._enu_out

        def compute(job: tuple) -> list[np.ndarray]:
            arr, stamps, t_min, t_max, T_job, _ = job
            if isinstance(arr, Path):
                arr = np.load(arr, allow_pickle=False)
                stamps = np.load(stamps, allow_pickle=False)
            pts_enu, valid = _cloud_points(smoothed, arr, stamps, t_min, t_max, T_job, offset,
                                           slice_s)
            if enu:
                return [georeferenced_array(arr, pts_enu, stamps)]
            return [pts_enu, valid]

        return _AheadWorker.start(jobs, compute, {k: job[4] for k, job in jobs.items()})

    def destroy_node(self) -> None:
        if self._spool_dir is not None:
            shutil.rmtree(self._spool_dir, ignore_errors=True)
            self._spool_dir = None
        super().destroy_node()


def _immutable_buffer(a: np.ndarray) -> bool:
    """Is ``a`` a read-only view of a ``bytes`` object (a message's own immutable buffer,
    as the replay and the recorder's reader give)? Then keeping the view (the spool, the
    waiting queue) needs no copy: no one can change those bytes."""
    if a.flags.writeable:
        return False
    b = a
    while isinstance(b, np.ndarray):
        b = b.base
    if isinstance(b, memoryview):
        return b.readonly and isinstance(b.obj, bytes)
    return isinstance(b, bytes)


def _cloud_points(nav_all: Any, arr: np.ndarray, stamps: np.ndarray, t_min: int, t_max: int,
                  T_base_lidar: np.ndarray, clock_offset_s: float, slice_s: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``(points (N, 3) float64 ENU, valid (N,))`` of one cloud, with the trajectory's
    epochs over its time span (the same code in this process and in the worker)."""
    traj = nav_all.slice_ns(t_min, t_max).pose_trajectory()
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    return georeference_points(traj, xyz, stamps, T_base_lidar, clock_offset_s, slice_s)


class _AheadWorker:
    """A forked process computing ``compute(job)`` for ``jobs`` (``{key: job}``, in key
    order) ahead of the caller, who takes the results in the same order (:meth:`take`).

    The worker runs numpy code only (no logging, no files but the spool's, no message
    objects): the parent has other threads (the recording's writer, a merge), whose
    locks a forked child must never touch. Results go through a shared anonymous mmap of
    ``slots`` slots (each as large as the largest job's ``job[-1]`` bytes, together about
    :attr:`RING_BYTES`), used in turn; a small message per result on a pipe says where;
    the caller copies a result out and gives its slot back (a credit). The caller waits
    only for the job the worker is on: a job the worker has not started when the caller
    needs it is computed by the caller (None), who tells the worker to go on past it, so
    the two share the work when the caller is the faster one and none is done twice. Any
    failure (fork, the worker's exception or death, no result within :attr:`TIMEOUT_S`)
    is logged as an error and :meth:`take` returns None from then on: the caller
    computes in-process.
    """

    RING_BYTES = 16 * 1024 * 1024
    TIMEOUT_S = 60.0
    _MSG = struct.Struct("<qq")  # caller -> worker: (slots given back, first job wanted)

    def __init__(self, pid: int, conn: Any, shm: mmap.mmap, slot_bytes: int, slots: int,
                 keys: list[int], tags: dict[int, Any]) -> None:
        self.pid, self.conn, self.shm = pid, conn, shm
        self.slot_bytes, self.slots = slot_bytes, slots
        self.keys, self.tags = keys, tags
        self.index = {k: j for j, k in enumerate(keys)}
        self.failed = False
        self.ended = False  # the worker has sent all it will send
        self.used = 0       # results taken from the worker (the rest: computed here)
        self.started = -1   # the job the worker said it is on (or has done)

    @classmethod
    def start(cls, jobs: dict[int, tuple], compute: Any, tags: dict[int, Any]
              ) -> _AheadWorker | None:
        """Fork the worker; ``jobs[k][-1]``: an upper bound of job k's result bytes;
        ``tags``: what :meth:`take` returns beside each result (here: its mounting)."""
        from multiprocessing.connection import Pipe

        keys = sorted(jobs)
        slot_bytes = max(max(int(jobs[k][-1]) for k in keys), 1)
        slot_bytes = -(-slot_bytes // 64) * 64  # every slot starts 64-byte aligned
        slots = int(min(max(cls.RING_BYTES // slot_bytes, 2), len(keys)))
        opened: list = []
        try:
            shm = mmap.mmap(-1, slot_bytes * slots)  # MAP_SHARED | MAP_ANONYMOUS
            opened.append(shm)
            here, there = Pipe(duplex=True)
            opened += [here, there]
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
        except (OSError, ValueError) as exc:
            for h in opened:
                h.close()
            log.error("georeference: cannot start the finalize worker (%s): georeferencing "
                      "in this process", exc)
            return None
        if pid == 0:  # the worker
            code = 1
            try:
                # no collection here: a finaliser of the parent's garbage (a file's flush)
                # must not run in this copy of it
                gc.disable()
                here.close()
                # none of the parent's files (the recording, other workers' pipes: their
                # end-of-file must not wait for this process) but this pipe
                fd = there.fileno()
                os.closerange(3, fd)
                os.closerange(fd + 1, 1 << 16)
                code = cls._serve(there, shm, slot_bytes, slots, [jobs[k] for k in keys],
                                  compute)
            except BaseException:  # noqa: BLE001 - the parent falls back, it logs
                pass
            finally:
                os._exit(code)
        there.close()
        return cls(pid, here, shm, slot_bytes, slots, keys, tags)

    @classmethod
    def _serve(cls, conn: Any, shm: mmap.mmap, slot_bytes: int, slots: int, jobs: list,
               compute: Any) -> int:
        credits, want, sent, j = slots, 0, 0, 0
        while True:
            while conn.poll(0):  # the caller's credits and progress, without waiting
                c, w = cls._MSG.unpack(conn.recv_bytes())
                credits, want = credits + c, max(want, w)
            j = max(j, want)  # the jobs before want the caller did itself
            if j >= len(jobs):
                return 0
            if credits == 0:  # every slot holds a result the caller has not taken yet
                c, w = cls._MSG.unpack(conn.recv_bytes())
                credits, want = credits + c, max(want, w)
                continue
            conn.send(("start", j, None))  # the caller waits for this one, takes no other
            try:
                arrays = [np.ascontiguousarray(a) for a in compute(jobs[j])]
                need = sum(-(-a.nbytes // 8) * 8 for a in arrays)
                if need > slot_bytes:
                    raise ValueError(f"result of {need} bytes > slot of {slot_bytes}")
            except Exception:  # noqa: BLE001 - said to the parent, which redoes the rest
                conn.send(("error", j, traceback.format_exc(limit=4)))
                return 1
            pos = (sent % slots) * slot_bytes
            layout = []
            for a in arrays:
                view = np.ndarray(a.shape, a.dtype, buffer=shm, offset=pos)
                if a.dtype.names is not None:  # a structured array: copied as bytes
                    view.reshape(-1).view(np.uint8)[...] = a.reshape(-1).view(np.uint8)
                else:
                    view[...] = a
                del view
                layout.append((a.dtype, a.shape, pos))
                pos += -(-a.nbytes // 8) * 8
            conn.send(("ok", j, layout))
            sent += 1
            credits -= 1
            j += 1

    def take(self, key: int) -> tuple[Any, list[np.ndarray]] | None:
        """``(tag, arrays)`` for job ``key`` (the arrays copied out), or None: compute it
        here. Waits only for the job the worker is on; a job it has not started yet is
        left to the caller (and the worker goes on past it)."""
        if self.failed or self.ended:
            return None
        j = self.index.get(key)
        if j is None:
            return self._fail(f"cloud {key} is not one of its jobs")
        try:
            while True:
                if not self.conn.poll(0):
                    if self.started != j:  # not started: done here, the worker skips it
                        self.conn.send_bytes(self._MSG.pack(0, j + 1))
                        return None
                    if not self.conn.poll(self.TIMEOUT_S):
                        return self._fail(f"no result for cloud {key} within "
                                          f"{self.TIMEOUT_S:.0f} s")
                kind, jj, payload = self.conn.recv()
                if kind == "start":
                    self.started = jj
                    continue
                if kind != "ok":
                    return self._fail(f"cloud {self.keys[jj]}: {payload}")
                got = None
                if jj == j:
                    got = []
                    for dtype, shape, pos in payload:
                        src = np.ndarray(shape, dtype, buffer=self.shm, offset=pos)
                        got.append(pc2.copy_points(src) if dtype.names is not None
                                   else src.copy())
                        del src
                self.conn.send_bytes(self._MSG.pack(1, j))  # its slot is free again
                if jj == j:
                    self.used += 1
                    return self.tags[key], got
                if jj > j:  # cannot happen: the worker skips only jobs done here
                    return self._fail(f"result {jj} before {j}")
        except (EOFError, OSError) as exc:
            self._ended(exc)
        return None

    def _ended(self, exc: BaseException) -> None:
        """The worker's pipe closed: it is done (every job taken or computed here) or died."""
        self.ended = True
        status = None
        try:
            pid, st = os.waitpid(self.pid, 0)
            status = os.waitstatus_to_exitcode(st) if pid else None
            self.pid = 0
        except ChildProcessError:
            self.pid = 0
        if status != 0:
            why = f"it ended with status {status} ({exc!r})"
            try:  # the worker's own account of it, if it left one
                while self.conn.poll(0):
                    kind, jj, payload = self.conn.recv()
                    if kind == "error":
                        why = f"cloud {self.keys[jj]}: {payload}"
            except (EOFError, OSError):
                pass
            self._fail(why)

    def _fail(self, why: str) -> None:
        log.error("georeference: the finalize worker failed (%s): georeferencing the rest "
                  "in this process", why)
        self.failed = True
        self.close()
        return None

    def close(self) -> None:
        """End the worker (killed if still running) and free the shared memory."""
        if self.pid:
            import signal

            try:
                self.conn.close()
            except OSError:
                pass
            try:
                pid, _ = os.waitpid(self.pid, os.WNOHANG)
                if pid == 0:
                    os.kill(self.pid, signal.SIGKILL)
                    os.waitpid(self.pid, 0)
            except ChildProcessError:
                pass
            self.pid = 0
        else:
            try:
                self.conn.close()
            except OSError:
                pass
        try:
            self.shm.close()
        except BufferError:  # a view still exported: the garbage collector frees it
            pass


NODE_CLASS = GeoreferenceNode


def main(args: list[str] | None = None) -> None:
    """``ros2 run lidar_registration georeference``."""
    run_node(GeoreferenceNode, args)


if __name__ == "__main__":
    main()
