"""Deskew and fusion speed on synthetic data with exact truth.

- deskew of one 130,000-point sweep (float32, IMU + odometry ego-motion, 15 m/s,
  30 deg/s): the core ``MotionCorrector.correct`` (target <= 10 ms) and the full
  node path (PointCloud2 in -> PointCloud2 out, for information);
- fusion of 6 x 30,000 points (``TemporalFusion.add`` + ``fuse``; target <= 5 ms);
- ``PoseTrajectory.interpolate`` on 130,000 query times (before the rewrite: ~90 ms).

Writes bench/results/bench_motion.json. Run: ``python -m bench.bench_motion [--repeat 15]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from bench import best_of as _best
from bench import write_flat_results


def main(argv=None) -> int:
    """Time deskew / fusion / interpolation; print a table, write JSON."""
    from lidar_registration import fusion, motion, se3
    from lidar_registration import motion_synthetic as ms

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--points", type=int, default=130_000)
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
    write_flat_results("bench_motion", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
