"""Benchmark: online EM planar map per VLP-16 scan, and the closed form on 1,000 features.

    python -m bench.bench_planes [--sim DIR ...] [--keyframe-every N]

Targets (issue 8): online EM <= 10 ms per VLP-16 scan amortised (keyframes allowed);
closed-form similarity on 1,000 features <= 5 ms. Without ``--sim`` the scans are ray-cast
from the synthetic corridor / street of test/unit/planar_scenes.py (VLP-16 geometry, 1800
columns, 10 Hz at 5 m/s); ``--sim DIR`` (a ``simulate --full-truth`` output) uses the
simulator's truth hits with range noise instead. Writes bench/results/bench_planes.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _synthetic_scans(name: str):
    sys.path.insert(0, str(ROOT / "test" / "unit"))
    import planar_scenes as ps

    rng = np.random.default_rng(0)
    if name == "corridor":
        return ps.drive(ps.corridor(), [2, 0, 0], [58, 0, 0], 0.5, n_az=1800, rng=rng)
    return ps.drive(ps.urban(end_walls=True), [2, -2, 0], [118, -2, 0], 0.5, n_az=1800,
                    rng=rng)


def _sim_scans(sim_dir: str):
    sys.path.insert(0, str(ROOT))
    from bench.planes_truth import keyframes

    return list(keyframes(sim_dir, every_m=0.0))


def bench_em(scans, keyframe_every: int) -> dict:
    from lidar_registration.planes import OnlinePlanarMap

    m = OnlinePlanarMap()
    times = []
    for k, (pts, origin) in enumerate(scans):
        if k % keyframe_every:
            continue
        t0 = time.perf_counter()
        m.update(pts, origin)
        times.append(time.perf_counter() - t0)
    times = np.array(times)
    return {
        "scans": len(scans), "keyframes": len(times), "keyframe_every": keyframe_every,
        "points_per_scan": float(np.mean([len(p) for p, _ in scans])),
        "ms_per_keyframe_mean": 1e3 * float(times.mean()),
        "ms_per_keyframe_p95": 1e3 * float(np.percentile(times, 95)),
        "ms_per_scan_amortised": 1e3 * float(times.sum() / len(scans)),
        "planes": len(m.planes), "explained_fraction": m.explained_fraction,
        "active_points_final": m.active_points,
    }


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
    ap.add_argument("--keyframe-every", type=int, default=3, help="scans per EM update")
    args = ap.parse_args(argv)
    results = {"em": {}, "closed_form": bench_closed_form()}
    sources = {name: _synthetic_scans(name) for name in ("corridor", "urban")} \
        if not args.sim else {pathlib.Path(s).name: _sim_scans(s) for s in args.sim}
    for name, scans in sources.items():
        results["em"][name] = bench_em(scans, args.keyframe_every)
    out = ROOT / "bench" / "results" / "bench_planes.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"{'dataset':<14}{'scans':>7}{'kf':>5}{'ms/kf':>9}{'p95':>8}{'ms/scan':>9}"
          f"{'planes':>8}{'explained':>11}")
    for name, r in results["em"].items():
        print(f"{name:<14}{r['scans']:>7}{r['keyframes']:>5}{r['ms_per_keyframe_mean']:>9.1f}"
              f"{r['ms_per_keyframe_p95']:>8.1f}{r['ms_per_scan_amortised']:>9.2f}"
              f"{r['planes']:>8}{r['explained_fraction']:>11.3f}")
    cf = results["closed_form"]
    print(f"closed form, {cf['features']} features: {cf['ms_median']:.2f} ms median"
          f" ({cf['ms_min']:.2f} min)  target <= 5 ms")
    print("EM target: <= 10 ms per scan amortised")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
