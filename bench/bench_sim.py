"""Simulator speed: a 10 s urban vlp16 drive (default 0.2 deg columns), one ray-casting
thread. Target: <= 30 s wall time for simulate + write. Writes bench/results/bench_sim.json.

Run: ``python -m bench.bench_sim [--duration 10] [--sensor vlp16]``.
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time

from bench import write_flat_results


def main(argv=None) -> int:
    """Time simulate_drive and write_drive; print a table, write JSON."""
    from lidar_registration.sim import SimConfig, simulate_drive, write_drive

    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--sensor", default="vlp16")
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--resolution", type=float, default=None)
    args = ap.parse_args(argv)
    cfg = SimConfig(scenario=args.scenario, sensor=args.sensor, duration_s=args.duration,
                    seed=1, horizontal_resolution_deg=args.resolution, raycast_threads=1)
    t0 = time.perf_counter()
    drive = simulate_drive(cfg)
    t_sim = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        write_drive(drive, tmp)
        t_write = time.perf_counter() - t1
        size = sum(p.stat().st_size for p in pathlib.Path(tmp).rglob("*") if p.is_file())
    n_rays = len(drive.scans) * drive.lidar.n_columns * drive.lidar.n_lasers
    n_pts = sum(len(s.true_range_m) for s in drive.scans)
    result = {"scenario": args.scenario, "sensor": args.sensor, "duration_s": args.duration,
              "n_columns": drive.lidar.n_columns, "scans": len(drive.scans), "rays": n_rays,
              "points": n_pts, "simulate_s": round(t_sim, 3), "write_s": round(t_write, 3),
              "total_s": round(t_sim + t_write, 3), "target_total_s": 30.0,
              "rays_per_s": round(n_rays / t_sim), "output_mb": round(size / 1e6, 2)}
    write_flat_results("bench_sim", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
