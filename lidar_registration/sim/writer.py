"""Write a simulated drive: ``DIR/drive.mcap`` (+ rosbag2 ``metadata.yaml``) and ``DIR/truth/``."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from .config import EPOCH_NS
from .world import PLANAR_TOLERANCE_M, PLANE_OBSERVATION_RULE, observe_planes

log = logging.getLogger(__name__)

TOPICS = {"points": "/points", "imu": "/imu/data", "gnss_fix": "/gnss/fix",
          "gnss_vel": "/gnss/vel", "odom": "/odom", "tf_static": "/tf_static"}
FRAMES = {"map": "map", "odom": "odom", "base": "base_link", "lidar": "lidar", "gnss": "gnss"}

# Latencies from the measurement to the moment the message is logged (true clock).
IMU_LATENCY_NS = 500_000
ODOM_LATENCY_NS = 2_000_000
GNSS_LATENCY_NS = 40_000_000
LIDAR_LATENCY_NS = 3_000_000          # after the sweep end


def cloud_dtype(sensor: str, layout: str) -> np.dtype:
    """The published point layout."""
    if layout == "ouster":
        return np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring",
                                   "ambient", "range"],
                         "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2",
                                     "<u4"],
                         "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})
    if sensor == "4layer":
        return np.dtype({"names": ["x", "y", "z", "intensity", "layer", "column"],
                         "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<u2"],
                         "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 20})
    return np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                     "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                     "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})


def scan_array(scan, sensor: str, layout: str) -> np.ndarray:
    """Structured array of one scan in the published layout."""
    arr = np.zeros(len(scan.true_range_m), dtype=cloud_dtype(sensor, layout))
    arr["x"], arr["y"], arr["z"] = scan.points_lidar.T
    arr["intensity"] = scan.intensity
    if layout == "ouster":
        arr["t"] = scan.rel_time_ns.astype(np.uint32)
        arr["reflectivity"] = scan.intensity.astype(np.uint16)
        arr["ring"] = scan.ring
        arr["range"] = np.round(np.linalg.norm(scan.points_lidar, axis=1) * 1000).astype(np.uint32)
    elif sensor == "4layer":
        arr["layer"], arr["column"] = scan.ring, scan.column
    else:
        arr["ring"] = scan.ring
        arr["time"] = (scan.rel_time_ns * 1e-9).astype(np.float32)
    return arr


def _rounded(obj: dict) -> dict:
    """Object box with coordinates rounded to 0.1 mm (keeps the JSON small)."""
    out = {}
    for k, v in obj.items():
        if isinstance(v, (list, tuple)):
            out[k] = [round(float(x), 4) for x in v]
        elif isinstance(v, float):
            out[k] = round(v, 6)
        else:
            out[k] = v
    return out


def _stamp_str(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _write_tum(path, stamps_ns, T):
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    with open(path, "w") as f:
        f.write("# t_s x y z qx qy qz qw (true clock; T_map_frame, ENU)\n")
        for ns, p, qq in zip(stamps_ns.tolist(), T[:, :3, 3], q):
            f.write(f"{_stamp_str(ns)} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                    f"{qq[0]:.10f} {qq[1]:.10f} {qq[2]:.10f} {qq[3]:.10f}\n")


def write_drive(drive, out_dir, write_bag: bool = True) -> dict:
    """Write the bag and the truth; returns {name: path}."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    truth_dir = out_dir / "truth"
    files.update(write_truth(drive, truth_dir))
    if write_bag:
        files["bag"] = str(write_bag_file(drive, out_dir / "drive.mcap"))
        from lidar_registration.io.bags import write_rosbag2_metadata
        files["metadata"] = str(write_rosbag2_metadata(out_dir))
    return files


def write_bag_file(drive, path) -> Path:
    """All sensor topics into one MCAP (zstd chunks), ordered by log time."""
    from lidar_registration import msgs
    from lidar_registration.io.bags import McapWriter
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.msgs.convert import (
        make_odometry,
        make_tf_message,
        make_transform_stamped,
        vector3,
    )

    cfg = drive.config
    t_ns = drive.t_to_ns
    events = []                                   # (log_ns, priority, kind, index)
    for i in range(len(drive.imu.t_s)):
        events.append((int(t_ns(drive.imu.t_s[i])) + IMU_LATENCY_NS, 1, "imu", i))
    for i in range(len(drive.odom.t_s)):
        events.append((int(t_ns(drive.odom.t_s[i])) + ODOM_LATENCY_NS, 2, "odom", i))
    if drive.gnss is not None:
        for i in range(len(drive.gnss.t_s)):
            if drive.gnss.valid[i] or cfg.gnss_outage_mode == "nofix":
                events.append((int(t_ns(drive.gnss.t_s[i])) + GNSS_LATENCY_NS, 3, "fix", i))
                if cfg.gnss_vel and drive.gnss.valid[i]:
                    events.append((int(t_ns(drive.gnss.t_s[i])) + GNSS_LATENCY_NS, 4, "vel", i))
    period_ns = int(round(drive.lidar.period_s * 1e9))
    for i, scan in enumerate(drive.scans):
        events.append((scan.start_true_ns + period_ns + LIDAR_LATENCY_NS, 5, "points", i))
    events.sort()

    imu, gnss, odom = drive.imu, drive.gnss, drive.odom
    zero9 = np.zeros(9)
    no_orient = zero9.copy()
    no_orient[0] = -1.0
    gyro_cov = np.diag([imu.gyro_sigma ** 2] * 3).reshape(9)
    acc_cov = np.diag([imu.accel_sigma ** 2] * 3).reshape(9)
    Status = msgs.get_type("sensor_msgs/msg/NavSatStatus")
    service = 1 | 2 | 8
    with McapWriter(path) as w:
        T_base_gnss = np.eye(4)
        T_base_gnss[:3, 3] = drive.calibration.gnss_lever_arm_m
        tf = make_tf_message([
            make_transform_stamped(drive.T_base_lidar, FRAMES["base"], FRAMES["lidar"], EPOCH_NS),
            make_transform_stamped(T_base_gnss, FRAMES["base"], FRAMES["gnss"], EPOCH_NS)])
        w.write(TOPICS["tf_static"], tf, EPOCH_NS)
        for log_ns, _, kind, i in events:
            if kind == "imu":
                stamp = int(t_ns(imu.t_s[i]))
                msg = msgs.Imu(header=msgs.make_header(stamp, FRAMES["base"]),
                               orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                               orientation_covariance=no_orient,
                               angular_velocity=vector3(imu.gyro[i]),
                               angular_velocity_covariance=gyro_cov,
                               linear_acceleration=vector3(imu.accel[i]),
                               linear_acceleration_covariance=acc_cov)
                w.write(TOPICS["imu"], msg, log_ns)
            elif kind == "odom":
                stamp = int(t_ns(odom.t_s[i]))
                T = np.eye(4)
                c, s = np.cos(odom.yaw[i]), np.sin(odom.yaw[i])
                T[:2, :2] = [[c, -s], [s, c]]
                T[:2, 3] = odom.xy[i]
                dist = 0.01 + 0.02 * float(np.abs(odom.speed[: i + 1]).sum() / cfg.odom_rate_hz)
                pose_cov = np.diag([dist ** 2, dist ** 2, 1e6, 1e6, 1e6,
                                    (0.01 + 0.01 * dist) ** 2])
                twist_cov = np.diag([odom.speed_sigma ** 2, 1e-4, 1e6, 1e6, 1e6,
                                     odom.yaw_rate_sigma ** 2])
                msg = make_odometry(T, stamp, FRAMES["odom"], FRAMES["base"], pose_cov,
                                    twist_linear=np.array([odom.speed[i], 0.0, 0.0]),
                                    twist_angular=np.array([0.0, 0.0, odom.yaw_rate[i]]),
                                    twist_cov6=twist_cov)
                w.write(TOPICS["odom"], msg, log_ns)
            elif kind == "fix":
                stamp = int(t_ns(gnss.t_s[i]))
                ok = bool(gnss.valid[i])
                cov = np.diag(gnss.sigma_enu ** 2).reshape(9) if ok else zero9.copy()
                msg = msgs.NavSatFix(
                    header=msgs.make_header(stamp, FRAMES["gnss"]),
                    status=Status(status=gnss.status if ok else -1, service=service),
                    latitude=float(gnss.llh[i, 0]), longitude=float(gnss.llh[i, 1]),
                    altitude=float(gnss.llh[i, 2]), position_covariance=cov,
                    position_covariance_type=2 if ok else 0)
                w.write(TOPICS["gnss_fix"], msg, log_ns)
            elif kind == "vel":
                stamp = int(t_ns(gnss.t_s[i]))
                cov = np.diag([gnss.vel_sigma ** 2] * 3 + [1e6] * 3).reshape(36)
                msg = msgs.TwistWithCovarianceStamped(
                    header=msgs.make_header(stamp, FRAMES["gnss"]),
                    twist=msgs.TwistWithCovariance(
                        twist=msgs.Twist(linear=vector3(gnss.vel_enu[i]),
                                         angular=vector3(np.zeros(3))), covariance=cov))
                w.write(TOPICS["gnss_vel"], msg, log_ns)
            else:
                scan = drive.scans[i]
                arr = scan_array(scan, cfg.sensor, cfg.layout)
                cloud = pc2.create_cloud_from_array(
                    msgs.make_header(scan.stamp_ns, FRAMES["lidar"]), arr, is_dense=True)
                w.write(TOPICS["points"], cloud, log_ns)
    return Path(path)


def write_truth(drive, truth_dir) -> dict:
    """The truth folder (DEVELOPING.md format)."""
    import open3d as o3d

    truth_dir = Path(truth_dir)
    truth_dir.mkdir(parents=True, exist_ok=True)
    cfg, world = drive.config, drive.world
    files = {}
    # Poses.
    n = int(np.floor(cfg.duration_s * cfg.truth_rate_hz)) + 1
    t_s = np.arange(n) / cfg.truth_rate_hz
    stamps = drive.t_to_ns(t_s)
    T_mb = drive.trajectory.pose_matrices(t_s)
    _write_tum(truth_dir / "poses_base.tum", stamps, T_mb)
    _write_tum(truth_dir / "poses_lidar.tum", stamps, T_mb @ drive.T_base_lidar)
    files["poses_base"] = str(truth_dir / "poses_base.tum")
    # Calibration.
    for name, cal in (("calibration_true.yaml", drive.calibration),
                      ("calibration_nominal.yaml", drive.nominal_calibration)):
        (truth_dir / name).write_text(yaml.safe_dump(cal.as_dict(), sort_keys=False,
                                                     default_flow_style=None))
    # Scene.
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(world.vertices),
                                     o3d.utility.Vector3iVector(world.triangles.astype(np.int32)))
    o3d.io.write_triangle_mesh(str(truth_dir / "scene.ply"), mesh, write_ascii=False,
                               compressed=False, print_progress=False)
    np.save(truth_dir / "scene_labels.npy", world.labels.astype(np.int32))
    # Objects per scan.
    objs = [{"stamp_ns": s.stamp_ns, "objects": [_rounded(o) for o in s.objects]}
            for s in drive.scans]
    (truth_dir / "objects.json").write_text(json.dumps(objs))
    # Per-point truth.
    offsets = np.concatenate([[0], np.cumsum([len(s.true_range_m) for s in drive.scans])])
    arrays = {
        "scan_stamps_ns": np.array([s.stamp_ns for s in drive.scans], np.int64),
        "scan_start_true_ns": np.array([s.start_true_ns for s in drive.scans], np.int64),
        "offsets": offsets.astype(np.int64),
        "point_stamps_ns": np.concatenate([s.point_stamps_ns for s in drive.scans]
                                          ).astype(np.int64) if drive.scans else
        np.zeros(0, np.int64),
        "true_range_m": np.concatenate([s.true_range_m for s in drive.scans]).astype(np.float32)
        if drive.scans else np.zeros(0, np.float32),
        "label": np.concatenate([s.label for s in drive.scans]).astype(np.int32)
        if drive.scans else np.zeros(0, np.int32),
        "laser": np.concatenate([s.laser for s in drive.scans]).astype(np.uint8)
        if drive.scans else np.zeros(0, np.uint8),
    }
    plane_id = (np.concatenate([_plane_ids(s) for s in drive.scans]) if drive.scans
                else np.zeros(0, np.int32))
    if cfg.full_truth and drive.scans:
        arrays["hit_enu"] = np.concatenate([s.hit_enu for s in drive.scans])
        arrays["plane_id"] = plane_id
    np.savez_compressed(truth_dir / "points_truth.npz", **arrays)
    # Sensor truth (not in the contract; handy for sensor-level checks).
    imu = drive.imu
    np.savez_compressed(truth_dir / "imu_truth.npz", stamps_ns=drive.t_to_ns(imu.t_s),
                        gyro_true=imu.gyro_true, accel_true=imu.accel_true,
                        gyro_bias=imu.gyro_bias, accel_bias=imu.accel_bias)
    if drive.gnss is not None:
        np.savez_compressed(truth_dir / "gnss_truth.npz", stamps_ns=drive.t_to_ns(drive.gnss.t_s),
                            antenna_enu=drive.gnss.antenna_enu_true,
                            error_enu=drive.gnss.error_enu,
                            valid=drive.gnss.valid)
    # Control points.
    targets = []
    for tgt in world.targets:
        llh = drive.enu.to_geodetic(np.array([tgt["center_enu"]]))[0]
        targets.append({**tgt, "lat_deg": float(llh[0]), "lon_deg": float(llh[1]),
                        "h_m": float(llh[2])})
    (truth_dir / "control_points.json").write_text(json.dumps(
        {"targets": targets, "observations": drive.control_observations}))
    # Scenario.
    lid = drive.lidar
    scenario = {
        "scenario": cfg.scenario, "sensor": cfg.sensor, "seed": cfg.seed,
        "world_seed": cfg.effective_world_seed, "duration_s": cfg.duration_s,
        "epoch_ns": EPOCH_NS, "origin": drive.enu.as_dict(),
        "gnss_outages_ns": [[int(drive.t_to_ns(a)), int(drive.t_to_ns(b))]
                            for a, b in drive.gnss_outages_s],
        "gnss_outage_mode": cfg.gnss_outage_mode, "gnss_frame_offset": list(cfg.gnss_frame_offset),
        "planes": _observed_planes(world.planes, plane_id, drive.scans),
        "planes_rule": {**PLANE_OBSERVATION_RULE, "planar_tolerance_m": PLANAR_TOLERANCE_M},
        "topics": TOPICS, "frames": FRAMES,
        "lidar": {"model": lid.name, "rate_hz": lid.rate_hz, "n_columns": lid.n_columns,
                  "elevations_deg_firing_order": lid.elevations_deg.tolist(),
                  "rings_firing_order": lid.rings().tolist(),
                  "azimuth_start_rad": lid.azimuth_start_rad,
                  "azimuth_span_rad": lid.azimuth_span_rad, "laser_dt_s": lid.laser_dt_s,
                  "column_dt_s": lid.period_s * lid.scan_fraction / lid.n_columns,
                  "sweep_duration_s": lid.period_s * lid.scan_fraction,
                  "range_sigma_m": lid.range_sigma_m, "max_range_m": lid.max_range_m,
                  "min_range_m": lid.min_range_m, "layout": cfg.layout,
                  "stamp": "sweep_start"},
        "imu": {"grade": cfg.imu_grade, "rate_hz": cfg.imu_rate_hz,
                "gyro_sigma": imu.gyro_sigma, "accel_sigma": imu.accel_sigma},
        "gnss": None if drive.gnss is None else {
            "grade": cfg.gnss_grade, "rate_hz": cfg.gnss_rate_hz,
            "sigma_enu_m": drive.gnss.sigma_enu.tolist(), "vel_sigma_mps": drive.gnss.vel_sigma},
        "odom": {"rate_hz": cfg.odom_rate_hz, "odom_scale_true": drive.calibration.odom_scale},
        "stationary_scans": [i for i, s in enumerate(drive.scans) if s.stationary],
        "n_scans": len(drive.scans),
    }
    (truth_dir / "scenario.json").write_text(json.dumps(scenario, indent=1))
    files["truth"] = str(truth_dir)
    return files


def _plane_ids(scan) -> np.ndarray:
    if scan.plane_id is None:
        return np.full(len(scan.true_range_m), -1, np.int32)
    return scan.plane_id.astype(np.int32)


def _observed_planes(planes, plane_id, scans) -> list:
    """The truth surfaces with their observation by the drive (``observe_planes``)."""
    out = [dict(p) for p in planes]
    hits = np.concatenate([s.hit_enu for s in scans]) if scans else np.zeros((0, 3))
    observe_planes(out, plane_id, hits)
    return out
