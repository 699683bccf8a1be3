"""Benchmark: online EM planar map per VLP-16 scan, and the closed form on 1,000 features.

    python -m bench.bench_planes [--sim DIR ...] [--keyframe-distance M] [--keyframe-max-skip N]

Targets (issue 8): online EM <= 10 ms per VLP-16 scan amortised (keyframes allowed);
closed-form similarity on 1,000 features <= 5 ms. Without ``--sim`` the scans are ray-cast
from the synthetic corridor / street of test/unit/planar_scenes.py (VLP-16 geometry, 1800
columns, 10 Hz at 5 m/s); ``--sim DIR`` (a ``simulate --full-truth`` output) uses the
simulator's truth hits with range noise instead (and scores the map against the simulator's
planar truth). Writes bench/results/bench_planes.json (bench_planes_sim.json with --sim).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
#: the keyframe policy of the benchmark (and of config/map_building.yaml planes section)
KEYFRAME_DISTANCE_M = 2.0
KEYFRAME_MAX_SKIP = 3


def _synthetic_scans(name: str):
    sys.path.insert(0, str(ROOT / "test" / "unit"))
    import planar_scenes as ps

    rng = np.random.default_rng(0)
    if name == "corridor":
        return ps.drive(ps.corridor(), [2, 0, 0], [58, 0, 0], 0.5, n_az=1800, rng=rng)
    return ps.drive(ps.urban(end_walls=True), [2, -2, 0], [118, -2, 0], 0.5, n_az=1800,
                    rng=rng)


def _sim_truth(sim_dir: str):
    path = pathlib.Path(sim_dir) / "truth" / "scenario.json"
    return json.loads(path.read_text()).get("planes") if path.exists() else None


def _sim_scans(sim_dir: str):
    sys.path.insert(0, str(ROOT))
    from bench.planes_truth import keyframes

    return list(keyframes(sim_dir, every_m=0.0))


def bench_em(scans, keyframe_distance_m: float, truth_planes=None,
             keyframe_max_skip: int = KEYFRAME_MAX_SKIP) -> dict:
    """Feed every scan; the map's keyframe policy (``keyframe_distance_m``,
    ``keyframe_max_skip``) decides which are applied. Amortised = all EM time / all scans.
    With ``truth_planes`` (simulator truth), the ``map.planes.*`` scores of the result."""
    import dataclasses

    from lidar_registration.planes import OnlinePlanarMap, PlanarMapConfig

    m = OnlinePlanarMap(dataclasses.replace(PlanarMapConfig(),
                                            keyframe_distance_m=keyframe_distance_m,
                                            keyframe_max_skip=keyframe_max_skip))
    wall, cpu = [], []
    for pts, origin in scans:
        t0, c0 = time.perf_counter(), time.process_time()
        applied = m.update(pts, origin)
        if applied:
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    wall, cpu = np.array(wall), np.array(cpu)
    out = {
        "scans": len(scans), "keyframes": len(wall), "keyframe_distance_m": keyframe_distance_m,
        "keyframe_max_skip": keyframe_max_skip,
        "points_per_scan": float(np.mean([len(p) for p, _ in scans])),
        "ms_per_keyframe_mean": 1e3 * float(wall.mean()),
        "ms_per_keyframe_p95": 1e3 * float(np.percentile(wall, 95)),
        "ms_per_scan_amortised": 1e3 * float(wall.sum() / len(scans)),
        "cpu_ms_per_scan_amortised": 1e3 * float(cpu.sum() / len(scans)),
        "planes": len(m.planes), "explained_fraction": m.explained_fraction,
        "active_points_final": m.active_points,
    }
    if truth_planes:
        from lidar_registration.evaluation.planes import score

        out["scores"] = score(m.to_json()["planes"], truth_planes, m.explained_fraction)
    return out


def bench_closed_form(n: int = 1000, repeats: int = 50) -> dict:
    from scipy.spatial.transform import Rotation

    from lidar_registration.similarity import ConjugateFeatures, estimate_similarity

    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    t = np.array([5.0, -2.0, 1.0])
    k = n // 4
    p = rng.uniform(-50, 50, (k, 3))
    v = rng.normal(size=(k, 3))
    nrm = rng.normal(size=(k, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    d = rng.uniform(-20, 20, k)
    lp = rng.uniform(-20, 20, (n - 3 * k, 3))
    ld = rng.normal(size=(n - 3 * k, 3))
    ld /= np.linalg.norm(ld, axis=1, keepdims=True)
    f = ConjugateFeatures(
        points_source=p, points_target=p @ R.T + t, vectors_source=v, vectors_target=v @ R.T,
        planes_source=np.c_[nrm, d], planes_target=np.c_[nrm @ R.T, d + nrm @ R.T @ t],
        lines_source=np.c_[lp, ld], lines_target=np.c_[lp @ R.T + t, ld @ R.T],
        point_weights=rng.uniform(0.5, 2, k), vector_weights=rng.uniform(0.5, 2, k))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        estimate_similarity(f)
        times.append(time.perf_counter() - t0)
    return {"features": n, "ms_median": 1e3 * float(np.median(times)),
            "ms_min": 1e3 * float(np.min(times))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", action="append", default=[], help="simulate --full-truth output")
    ap.add_argument("--keyframe-distance", type=float, default=KEYFRAME_DISTANCE_M,
                    help="EM update when the sensor moved this far (m); 0: every scan")
    ap.add_argument("--keyframe-max-skip", type=int, default=KEYFRAME_MAX_SKIP,
                    help="... or after this many skipped scans (0: off)")
    args = ap.parse_args(argv)
    import os

    results = {"load_average_1min": os.getloadavg()[0], "em": {},
               "closed_form": bench_closed_form()}
    sources = {name: (_synthetic_scans(name), None) for name in ("corridor", "urban")} \
        if not args.sim else {pathlib.Path(s).name: (_sim_scans(s), _sim_truth(s))
                              for s in args.sim}
    for name, (scans, truth) in sources.items():
        results["em"][name] = bench_em(scans, args.keyframe_distance, truth,
                                       args.keyframe_max_skip)
    out = ROOT / "bench" / "results" / ("bench_planes_sim.json" if args.sim
                                         else "bench_planes.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"load average {results['load_average_1min']:.1f} (2 cores)")
    print(f"{'dataset':<14}{'scans':>7}{'kf':>5}{'ms/kf':>9}{'p95':>8}{'ms/scan':>9}"
          f"{'cpu/scan':>9}{'planes':>8}{'explained':>11}")
    for name, r in results["em"].items():
        print(f"{name:<14}{r['scans']:>7}{r['keyframes']:>5}{r['ms_per_keyframe_mean']:>9.1f}"
              f"{r['ms_per_keyframe_p95']:>8.1f}{r['ms_per_scan_amortised']:>9.2f}"
              f"{r['cpu_ms_per_scan_amortised']:>9.2f}"
              f"{r['planes']:>8}{r['explained_fraction']:>11.3f}")
        if "scores" in r:
            sc = r["scores"]
            print(f"  {'':<12}count {sc['map.planes.count']} / true {sc['map.planes.true_count']}"
                  f", matched {sc['map.planes.matched_count']}, unmatched"
                  f" {sc['map.planes.unmatched_count']}, true found"
                  f" {sc['map.planes.true_found']}, normal error"
                  f" {sc['map.planes.normal_error_deg']:.3f} deg")
    cf = results["closed_form"]
    print(f"closed form, {cf['features']} features: {cf['ms_median']:.2f} ms median"
          f" ({cf['ms_min']:.2f} min)  target <= 5 ms")
    print("EM target: <= 10 ms per scan amortised")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
