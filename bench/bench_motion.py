"""Deskew and fusion speed on synthetic data with exact truth.

- deskew of one 130,000-point sweep (float32, IMU + odometry ego-motion, 15 m/s,
  30 deg/s): the core ``MotionCorrector.correct`` (target <= 10 ms) and the full
  node path (PointCloud2 in -> PointCloud2 out, for information);
- fusion of 6 x 30,000 points (``TemporalFusion.add`` + ``fuse``; target <= 5 ms);
- ``PoseTrajectory.interpolate`` on 130,000 query times (before the rewrite: ~90 ms);
- the per-scan node path of both nodes on the replay backend (no recording): a
  vlp16-sized (24,000 points) and an hdl64-sized (130,000 points) drive of 30 scans
  with IMU + odometry, Velodyne layout: ``motion_correction`` and ``temporal_fusion``
  callback means / minima (wall, as ``summary.json`` reports them) and the process CPU
  per scan of the two together (targets, vlp16: 7 ms and 6 ms; hdl64 proportionally).

Writes bench/results/bench_motion.json. Run: ``python -m bench.bench_motion [--repeat 15]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from bench import best_of as _best
from bench import write_flat_results


def node_path_per_scan(n_points: int, n_scans: int = 30, seed: int = 0) -> dict:
    """Both nodes on a replay of ``n_scans`` synthetic sweeps of ``n_points``: per-scan
    callback timings (ms; wall means/minima from the nodes' own accounting, CPU per scan of
    the pair)."""
    import time

    from lidar_registration import motion_synthetic as ms
    from lidar_registration import msgs
    from lidar_registration.msgs import convert
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.nodes.motion_correction import MotionCorrectionNode
    from lidar_registration.nodes.temporal_fusion import TemporalFusionNode
    from lidar_registration.runtime.replay import ReplayContext

    rng = np.random.default_rng(seed)
    t0 = 1_700_000_000_000_000_000
    drive = ms.SyntheticDrive(v_base=np.array([15.0, 0.0, 0.0]),
                              w_base=np.radians([0.0, 0.0, 30.0]),
                              T_base_lidar=ms.make_T_base_lidar(), t0_ns=t0)
    scene = ms.make_scene(rng, int(n_points * 1.15))
    layout = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                       "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                       "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    zeros9 = np.zeros(9)
    events = [(t0, "/tf_static", "tf2_msgs/msg/TFMessage", convert.make_tf_message(
        [convert.make_transform_stamped(drive.T_base_lidar, "base_link", "lidar", t0)]))]
    first = t0 + 500_000_000
    end = first + (n_scans + 2) * 100_000_000
    for s, w in zip(*drive.imu(t0, end), strict=True):
        events.append((int(s) + 500_000, "/imu/data", "sensor_msgs/msg/Imu", msgs.Imu(
            header=msgs.make_header(int(s), "base_link"),
            orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=zeros9, angular_velocity=convert.vector3(w),
            angular_velocity_covariance=zeros9, linear_acceleration=convert.vector3(np.zeros(3)),
            linear_acceleration_covariance=zeros9)))
    for s, T, v in zip(*drive.odometry(t0, end), strict=True):
        events.append((int(s) + 500_000, "/odom", "nav_msgs/msg/Odometry",
                       convert.make_odometry(T, int(s), "odom", "base_link", twist_linear=v)))
    for k in range(n_scans):
        start = first + k * 100_000_000
        pts, st = drive.sweep(scene, start, rng)
        pts, st = pts[:n_points], st[:n_points]
        arr = np.zeros(len(pts), layout)
        arr["x"], arr["y"], arr["z"] = pts.T.astype(np.float32)
        arr["time"] = ((st - start) * 1e-9).astype(np.float32)
        events.append((start + 101_000_000, "/points", "sensor_msgs/msg/PointCloud2",
                       pc2.create_cloud_from_array(msgs.make_header(start, "lidar"), arr)))
    events.sort(key=lambda e: e[0])
    ctx = ReplayContext()
    mc = MotionCorrectionNode(context=ctx, parameter_overrides={"use_sim_time": True})
    fu = TemporalFusionNode(context=ctx, parameter_overrides={"use_sim_time": True})
    cpu_scan = []
    for t, topic, typename, msg in events:
        c = time.process_time()
        ctx.inject(topic, typename, msg, t)
        if topic == "/points":
            cpu_scan.append((time.process_time() - c) * 1e3)
    m_ms = np.asarray(mc.timings["points"][2:]) * 1e3      # (the first two: warm-up)
    f_ms = np.asarray(fu.timings["points/deskewed"][2:]) * 1e3
    return {"points": n_points, "scans": len(m_ms),
            "motion_ms_mean": round(float(m_ms.mean()), 2),
            "motion_ms_min": round(float(m_ms.min()), 2),
            "fusion_ms_mean": round(float(f_ms.mean()), 2),
            "fusion_ms_min": round(float(f_ms.min()), 2),
            "frames_fused_median": float(np.median(fu.frames_fused)),
            "pair_cpu_ms_mean": round(float(np.mean(cpu_scan[2:])), 2)}


def main(argv=None) -> int:
    """Time deskew / fusion / interpolation; print a table, write JSON."""
    from lidar_registration import fusion, motion, se3
    from lidar_registration import motion_synthetic as ms

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--points", type=int, default=130_000)
    ap.add_argument("--scans", type=int, default=30, help="scans of the node-path runs")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000_000_000_000
    drive = ms.SyntheticDrive(v_base=np.array([15.0, 0.0, 0.0]),
                              w_base=np.radians([0.0, 0.0, 30.0]),
                              T_base_lidar=ms.make_T_base_lidar(), t0_ns=t0)
    start = t0 + 1_000_000_000
    scene = ms.make_scene(rng, int(args.points * 1.15))
    pts, st = drive.sweep(scene, start, rng)
    pts, st = pts[:args.points].astype(np.float32), st[:args.points]
    n = len(pts)
    mc = motion.MotionCorrector(motion.MotionCorrectionConfig())
    for s, w in zip(*drive.imu(start - 300_000_000, start + 300_000_000), strict=True):
        mc.ego.add_imu(int(s), w)
    for s, T, v in zip(*drive.odometry(start - 300_000_000, start + 300_000_000), strict=True):
        mc.ego.add_odometry(int(s), T, v)
    valid = np.ones(n, bool)
    res = mc.correct(pts, st, valid, start, "field:time", drive.T_base_lidar)
    truth = drive.truth_at(pts, st, res.target_ns)
    err = float(np.sqrt(np.mean(np.sum((res.points - truth) ** 2, 1))))
    raw = float(np.sqrt(np.mean(np.sum((pts - truth) ** 2, 1))))
    d_min, d_cpu = _best(lambda: mc.correct(pts, st, valid, start, "field:time",
                                            drive.T_base_lidar), args.repeat)
    traj, _ = mc.ego.trajectory(int(st.min()), int(st.max()))
    core_min, core_cpu = _best(lambda: motion.deskew_points(pts, st, res.target_ns, traj,
                                                            drive.T_base_lidar), args.repeat)
    # full node path: message in, message out
    from lidar_registration import msgs
    from lidar_registration.msgs import pointcloud2 as pc2
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                   "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    arr = np.zeros(n, dt)
    arr["x"], arr["y"], arr["z"] = pts.T
    arr["time"] = (st - start) * 1e-9
    cloud = pc2.create_cloud_from_array(msgs.make_header(start, "lidar"), arr)

    def node_path():
        a = np.array(pc2.read_points(cloud), copy=True).reshape(-1)
        times = pc2.point_stamps_ns(cloud, a)
        xyz = np.column_stack([a["x"], a["y"], a["z"]])
        r = mc.correct(xyz, times.stamps_ns, times.valid, start, times.source,
                       drive.T_base_lidar)
        a["x"], a["y"], a["z"] = r.points.T
        a = motion.rewrite_time_field(a, times.field, times.convention, r.stamps_ns, r.valid,
                                      r.target_ns)
        return pc2.create_cloud_from_array(msgs.make_header(r.target_ns, "lidar"), a)

    n_min, n_cpu = _best(node_path, args.repeat)
    # fusion 6 x 30k
    tf = fusion.TemporalFusion(fusion.TemporalFusionConfig(window_size=6))
    clouds = []
    for k in range(7):
        a = np.zeros(30_000, dt)
        a["x"], a["y"], a["z"] = rng.normal(size=(3, 30_000)) * 20
        stamp = start + k * 100_000_000
        T = drive.T_world_lidar(np.array([stamp]))[0]
        clouds.append((stamp, a, T, stamp + (a["time"] * 1e9).astype(np.int64)))
    for stamp, a, T, s in clouds[:6]:
        tf.add(stamp, "lidar", a, T, "time", "relative", s)
    state = {"k": 6}

    def fuse_step():
        stamp, a, T, s = clouds[6]
        stamp = stamp + state["k"] * 100_000_000
        state["k"] += 1
        tf.add(stamp, "lidar", a, T, "time", "relative", s)
        return tf.fuse()

    f_min, f_cpu = _best(fuse_step, args.repeat)
    fused_n = len(tf.fuse().points)
    # interpolation on 130k query times
    traj2 = se3.PoseTrajectory.from_matrices(
        t0 + np.arange(200) * 5_000_000, drive.T_world_base(t0 + np.arange(200) * 5_000_000))
    q = rng.integers(traj2.start_ns, traj2.end_ns, n)
    i_min, i_cpu = _best(lambda: traj2.interpolate(q), args.repeat)
    iq_min, iq_cpu = _best(lambda: traj2.interpolate_quat(q), args.repeat)
    result = {
        "deskew_points": n, "deskew_ms_min": round(d_min, 2), "deskew_cpu_ms_min": round(d_cpu, 2),
        "deskew_target_ms": 10.0,
        "deskew_core_ms_min": round(core_min, 2), "deskew_core_cpu_ms_min": round(core_cpu, 2),
        "deskew_node_path_ms_min": round(n_min, 2),
        "deskew_node_path_cpu_ms_min": round(n_cpu, 2),
        "deskew_rmse_m": round(err, 6), "raw_rmse_m": round(raw, 4),
        "fusion_points": fused_n, "fusion_ms_min": round(f_min, 2),
        "fusion_cpu_ms_min": round(f_cpu, 2), "fusion_target_ms": 5.0,
        "interpolate_130k_ms_min": round(i_min, 2), "interpolate_130k_cpu_ms_min": round(i_cpu, 2),
        "interpolate_quat_130k_ms_min": round(iq_min, 2),
        "interpolate_quat_130k_cpu_ms_min": round(iq_cpu, 2),
    }
    for name, n_pts in (("vlp16", 24_000), ("hdl64", 130_000)):
        for k, v in node_path_per_scan(n_pts, args.scans).items():
            if v is not None:
                result[f"node_path_{name}_{k}"] = v
    result["node_path_target_motion_ms_vlp16"] = 7.0
    result["node_path_target_fusion_ms_vlp16"] = 6.0
    write_flat_results("bench_motion", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
