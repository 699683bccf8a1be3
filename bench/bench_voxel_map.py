"""Benchmark: voxel-map insert cost per scan against the map's size, on a long drive.

    python -m bench.bench_voxel_map [--scans 6000] [--ref-scans 2500] [--points 25000]

A synthetic straight street (ground 20 m wide, walls at y = +-10 m up to 12 m), 25k points
per scan over +-40 m along the street, 1 m per scan (at 10 Hz a 10 m/s drive: 6000 scans
are 10 minutes), 0.25 m voxels, K = 8 (config/map_building.yaml): every scan maps about
1400 new voxels, so the map grows to about 8.5 M voxels. The map (``VoxelHashMap``, hash
table key index) and the reference (``SortedKeyVoxelMap`` of test/unit/test_voxel_map.py,
the sorted key array of the earlier versions, O(map size) per scan) take the same scans
alternately, the reference for the first ``--ref-scans`` only (it gets slow). Insert CPU
time per scan (``time.process_time``) is reported per window of 250 scans: median, mean
(with the storage doublings' copies), and the map size at the window's end; also
``local_map`` (40 m, 2 per voxel, as map_building's target rebuilds) every 20 scans, and
the process's peak RSS. Writes bench/results/bench_voxel_map.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
WINDOW = 250


def _scan(rng, x0: float, n: int) -> np.ndarray:
    """A scan of the street around x0 (world frame)."""
    x = x0 + rng.uniform(-40, 40, n)
    kind = rng.integers(0, 3, n)
    y = np.where(kind == 0, rng.uniform(-10, 10, n), np.where(kind == 1, -10.0, 10.0))
    z = np.where(kind == 0, 0.0, rng.uniform(0, 12, n))
    return np.column_stack([x, y, z]) + rng.normal(0, 0.02, (n, 3))


def run(scans: int, ref_scans: int, points: int, along_y: bool = False) -> dict:
    sys.path.insert(0, str(ROOT / "test" / "unit"))
    from test_voxel_map import SortedKeyVoxelMap

    from lidar_registration.voxel_map import VoxelHashMap, VoxelMapConfig

    cfg = VoxelMapConfig(voxel_size_m=0.25, max_points_per_voxel=8)
    maps = {"new": VoxelHashMap(cfg)}
    if ref_scans > 0:
        maps["ref"] = SortedKeyVoxelMap(cfg)
    rng = np.random.default_rng(0)
    t_ins = {k: [] for k in maps}
    t_lm = {k: [] for k in maps}
    sizes = []
    for k in range(scans):
        p = _scan(rng, float(k), points)
        if along_y:  # the same street along y: local_map's x slab holds the whole drive
            p = p[:, [1, 0, 2]]
        names = list(maps) if k % 2 == 0 else list(maps)[::-1]  # alternate who goes first
        for name in names:
            vm = maps[name]
            c0 = time.process_time()
            vm.insert(p, tag=k, finite=True)
            t_ins[name].append(time.process_time() - c0)
            if k % 20 == 19:
                centre = np.array([0.0, k, 0.0]) if along_y else np.array([k, 0.0, 0.0])
                c0 = time.process_time()
                vm.local_map(centre, 40.0, max_per_voxel=2)
                t_lm[name].append(time.process_time() - c0)
        sizes.append(maps["new"].n_voxels if k % WINDOW == WINDOW - 1 or k == scans - 1
                     else -1)
        if "ref" in maps and k + 1 >= ref_scans:
            ref = maps.pop("ref")
            assert ref.n_points == maps["new"].n_points
            assert np.array_equal(ref.points(), maps["new"].points()), "ref != new"
            del ref
        if k % 1000 == 999:
            print(f"scan {k + 1}: {maps['new'].n_voxels} voxels, new "
                  f"{np.median(t_ins['new'][-WINDOW:]) * 1e3:.2f} ms", flush=True)
    windows = []
    for w0 in range(0, scans, WINDOW):
        row = {"scans": f"{w0}-{min(w0 + WINDOW, scans)}",
               "voxels_at_end": int(max(sizes[w0:w0 + WINDOW]))}
        for name in t_ins:
            seg = np.array(t_ins[name][w0:w0 + WINDOW]) * 1e3
            if len(seg):
                row[f"{name}_median_ms"] = round(float(np.median(seg)), 3)
                row[f"{name}_mean_ms"] = round(float(seg.mean()), 3)
                row[f"{name}_max_ms"] = round(float(seg.max()), 1)
            lm = np.array(t_lm[name][w0 // 20:(w0 + WINDOW) // 20]) * 1e3
            if len(lm):
                row[f"{name}_local_map_ms"] = round(float(np.median(lm)), 2)
        windows.append(row)
    return {"scans": scans, "ref_scans": ref_scans, "points_per_scan": points,
            "along_y": along_y, "voxels": int(maps["new"].n_voxels),
            "map_points": int(maps["new"].n_points), "nbytes": int(maps["new"].nbytes),
            "windows": windows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=6000)
    ap.add_argument("--ref-scans", type=int, default=2500,
                    help="scans the sorted-key reference takes too (0: none)")
    ap.add_argument("--points", type=int, default=25000)
    ap.add_argument("--along-y", action="store_true",
                    help="drive along y (local_map's worst case for the sorted keys)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "bench_voxel_map.json"))
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    res = run(args.scans, args.ref_scans, args.points, args.along_y)
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    res["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3)
    res["load_avg_start_end"] = [round(load0[0], 2), round(os.getloadavg()[0], 2)]
    cols = [c for c in res["windows"][0] if c != "scans"]
    print(f"{'scans':>11} " + " ".join(f"{c:>16}" for c in cols))
    for row in res["windows"]:
        print(f"{row['scans']:>11} " + " ".join(f"{row.get(c, ''):>16}" for c in cols))
    print({k: v for k, v in res.items() if k != "windows"})
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
