"""Georeferencing and GNSS/INS filter speed.

- ``georeference_points`` on one 130,000-point scan (hdl64 size, 0.1 s sweep, 200 Hz
  trajectory, lever arm + boresight): node-blend path (``slice_s`` = 0.2 ms, target
  <= 10 ms) and the exact per-point Slerp (``slice_s`` = 0) for comparison, with the
  maximum difference between the two;
- the full node conversion (PointCloud2 in -> georeferenced PointCloud2 out) for
  information;
- the filter on 60 s of 200 Hz IMU + 10 Hz fixes + 10 Hz GNSS velocity + 50 Hz odometry
  (target >= 20x real time), and the RTS smoothing of that run.

Writes bench/results/bench_georef.json. Run: ``python -m bench.bench_georef [--repeat 15]``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np
from scipy.spatial.transform import Rotation

from bench import best_of as _best

T0 = 1_700_000_000_000_000_000




def _drive(duration_s: float, rng):
    """A turning, accelerating drive: (imu_t, accel, gyro, fix_t, fix_enu, truth fn)."""
    h = 1e-4

    def p_fn(t):
        t = np.asarray(t, float)
        yaw = 0.15 * t + 0.3 * np.sin(0.2 * t)
        s = 10.0 * t + 2.0 * np.sin(0.3 * t)
        return np.column_stack([s * np.cos(0.05 * t), s * np.sin(0.05 * t) + 5 * np.sin(yaw),
                                0.5 * np.sin(0.1 * t)])

    t = np.arange(0.0, duration_s, 1 / 200.0)
    p = p_fn(t)
    v = (p_fn(t + h) - p_fn(t - h)) / (2 * h)
    a = (p_fn(t + h) - 2 * p + p_fn(t - h)) / h ** 2

    def rot(tt):
        vv = (p_fn(tt + h) - p_fn(tt - h)) / (2 * h)
        return Rotation.from_euler("z", np.arctan2(vv[:, 1], vv[:, 0])[:, None])

    R = rot(t)
    gyro = (rot(t - h).inv() * rot(t + h)).as_rotvec() / (2 * h)
    accel = R.inv().apply(a + [0, 0, 9.80665]) + rng.normal(0, 0.01, (len(t), 3))
    gyro = gyro + rng.normal(0, 5e-4, (len(t), 3))
    speed = np.linalg.norm(v, axis=1)
    return t, accel, gyro, p, v, speed


def _smoothed_inputs(repeat: int) -> dict:
    """What each smoothed Odometry / TF message needs (quaternion, floored pose covariance,
    body velocity R^T v) for a 1500-epoch trajectory: the old per-message computation
    (one floor and one product per message, the quaternions already batched) against
    :meth:`GeoreferenceNode._smoothed_batch` (the same values, checked)."""
    from lidar_registration.gnss_ins import NavTrajectory
    from lidar_registration.nodes.georeference import GeoreferenceNode
    from lidar_registration.runtime.replay import ReplayContext

    rng = np.random.default_rng(1)
    n = 1500
    A = rng.normal(size=(n, 6, 6)) * 0.01
    nav = NavTrajectory(T0 + np.arange(n, dtype=np.int64) * 20_000_000,
                        rng.normal(size=(n, 3)) * 100, rng.normal(size=(n, 3)) * 10,
                        Rotation.random(n, random_state=2).as_matrix(), np.ones((n, 6)),
                        A @ np.swapaxes(A, 1, 2))
    node = GeoreferenceNode(context=ReplayContext())
    node.fusion.last_fix_cov = np.diag([4e-4, 4e-4, 1e-3])

    def per_message():
        q = Rotation.from_matrix(nav.R_map_base).as_quat()
        return q, [(node._floor_covariance(nav.cov_pose[i]), nav.R_map_base[i].T @
                    nav.velocities[i]) for i in range(n)]

    def batched():
        node._smoothed_batch(nav)
        return node._smoothed_quat, node._smoothed_cov, node._smoothed_lin

    (q0, rows), (q1, cov, lin) = per_message(), batched()
    same = bool(np.array_equal(q0, q1) and all(
        np.array_equal(c, cov[i]) and np.array_equal(v, lin[i]) for i, (c, v) in
        enumerate(rows)))
    _, c_per = _best(per_message, max(3, repeat // 3))
    _, c_batch = _best(batched, max(3, repeat // 3))
    node.destroy_node()
    return {"per_message_cpu_ms": c_per, "batched_cpu_ms": c_batch, "messages": n,
            "identical": same}


def main(argv=None) -> int:
    """Time georeferencing and the filter; print a table, write JSON."""
    from lidar_registration import msgs
    from lidar_registration.georeference import (
        CalibrationConfig,
        georeference_points,
        georeferenced_array,
    )
    from lidar_registration.gnss_ins import FusionConfig, GnssInsFusion
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.se3 import PoseTrajectory

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--points", type=int, default=130_000)
    ap.add_argument("--filter-seconds", type=float, default=60.0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    results: dict = {}

    # --- georeferencing one scan
    t = np.arange(0.0, 2.0, 1 / 200.0)
    stamps = T0 + np.round(t * 1e9).astype(np.int64)
    traj = PoseTrajectory(stamps, Rotation.from_euler("zyx", np.column_stack(
        [0.5 * t, 0.02 * np.sin(t), 0.01 * t])), np.column_stack([15 * t, 2 * t, 0.1 * t]))
    n = args.points
    pts = rng.uniform(-80, 80, (n, 3)).astype(np.float32)
    pst = T0 + 500_000_000 + np.sort(rng.integers(0, 100_000_000, n))
    cal = CalibrationConfig(lever_arm_m=[0.42, -0.18, 1.35], boresight_rpy_deg=[0.35, -0.25, 0.45])
    T = cal.T_base_lidar
    fast = lambda: georeference_points(traj, pts, pst, T, 0.0042, 0.0002)  # noqa: E731
    exact = lambda: georeference_points(traj, pts, pst, T, 0.0042, 0.0)  # noqa: E731
    w_fast, c_fast = _best(fast, args.repeat)
    w_exact, c_exact = _best(exact, max(3, args.repeat // 3))
    diff = float(np.abs(fast()[0] - exact()[0]).max())
    results["georeference_points_130k"] = {"wall_ms": w_fast, "cpu_ms": c_fast,
                                           "target_ms": 10.0, "points": n}
    results["georeference_points_130k_exact_slerp"] = {"wall_ms": w_exact, "cpu_ms": c_exact}
    results["node_blend_vs_exact_max_m"] = diff

    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                   "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    arr = np.zeros(n, dt)
    arr["x"], arr["y"], arr["z"] = pts.T
    header_ns = T0 + 500_000_000
    arr["time"] = ((pst - header_ns) * 1e-9).astype(np.float32)
    cloud = pc2.create_cloud_from_array(msgs.make_header(header_ns, "lidar"), arr)

    def full():
        a = np.array(pc2.read_points(cloud), copy=True)
        st = pc2.point_stamps_ns(cloud, a).stamps_ns
        xyz = np.stack([a["x"], a["y"], a["z"]], axis=1).astype(np.float64)
        p, _ = georeference_points(traj, xyz, st, T, 0.0042, 0.0002)
        pc2.create_cloud_from_array(msgs.make_header(header_ns, "map"),
                                    georeferenced_array(a, p, st), is_dense=False)
    w_full, c_full = _best(full, max(3, args.repeat // 2))
    results["node_path_130k"] = {"wall_ms": w_full, "cpu_ms": c_full}

    # --- the filter
    dur = args.filter_seconds
    ti, accel, gyro, p, v, speed = _drive(dur, rng)
    imu_ns = T0 + np.round(ti * 1e9).astype(np.int64)
    events = [(int(imu_ns[i]), 0, i) for i in range(len(ti))]
    events += [(int(imu_ns[i]), 1, i) for i in range(0, len(ti), 20)]  # fix + vel 10 Hz
    events += [(int(imu_ns[i]), 2, i) for i in range(0, len(ti), 4)]   # odometry 50 Hz
    events.sort()
    stats = {}
    for smooth in (False, True):
        f = GnssInsFusion(FusionConfig(store_for_smoothing=smooth, accel_noise=0.01,
                                       gyro_noise=5e-4))
        cov = np.eye(3) * 1e-4
        c0, w0 = time.process_time(), time.perf_counter()
        for t_ns, kind, i in events:
            if kind == 0:
                f.add_imu(t_ns, accel[i], gyro[i])
            elif kind == 1:
                f.add_fix(t_ns, p[i] + rng.normal(0, 0.01, 3), cov)
                f.add_velocity(t_ns, v[i] + rng.normal(0, 0.02, 3), np.eye(3) * 4e-4)
            else:
                f.add_odometry(t_ns, speed[i])
        wall = time.perf_counter() - w0
        cpu = time.process_time() - c0
        key = "filter_store_for_smoothing" if smooth else "filter_online"
        stats[key] = {"wall_s": wall, "cpu_s": cpu, "x_realtime_wall": dur / wall,
                      "x_realtime_cpu": dur / cpu, "imu_hz": 200.0, "duration_s": dur,
                      "target_x_realtime": 20.0}
        if smooth:
            w0 = time.perf_counter()
            sm = f.smooth()
            stats["rts_smoothing"] = {"wall_s": time.perf_counter() - w0, "epochs": len(sm)}
    results.update(stats)

    # --- the smoothed odometry's per-message inputs (finalize): per message vs batched
    results["smoothed_message_inputs_1500"] = _smoothed_inputs(args.repeat)

    out = pathlib.Path(__file__).resolve().parent / "results" / "bench_georef.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"{'benchmark':42s} {'wall':>10s} {'cpu':>10s}  target")
    print(f"{'georeference_points 130k (0.2 ms nodes)':42s} {w_fast:8.2f}ms {c_fast:8.2f}ms"
          "  <= 10 ms")
    print(f"{'georeference_points 130k (exact Slerp)':42s} {w_exact:8.2f}ms {c_exact:8.2f}ms")
    print(f"{'  max |blend - exact|':42s} {diff * 1e3:8.5f}mm")
    print(f"{'node path 130k (read, georef, build cloud)':42s} {w_full:8.2f}ms "
          f"{c_full:8.2f}ms")
    for key in ("filter_online", "filter_store_for_smoothing"):
        s = stats[key]
        print(f"{key + f' ({dur:.0f} s @ 200 Hz)':42s} {s['x_realtime_wall']:8.1f}x  "
              f"{s['x_realtime_cpu']:8.1f}x   >= 20x real time")
    print(f"{'rts_smoothing':42s} {stats['rts_smoothing']['wall_s']:8.2f}s")
    sm = results["smoothed_message_inputs_1500"]
    print(f"{'smoothed msg inputs 1500 (per msg / batch)':42s} {sm['per_message_cpu_ms']:8.2f}ms "
          f"{sm['batched_cpu_ms']:8.2f}ms")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
