"""Map building benchmark: time per scan (vs KISS-ICP), map accuracy, GNSS-free drift.

Parts (all in one run, written to bench/results/bench_mapping.json):

1. ``timing``: map update (registration + voxel map) per scan on synthetic ray-cast
   VLP-16 and HDL-64 street scans (lidar_registration.mapping_synthetic), one thread,
   next to KISS-ICP's pipeline on the same scans.
2. ``sps`` / ``rtk``: a simulated urban drive (``lidar-registration simulate``), its
   scans georeferenced with the TRUE per-point poses plus a synthetic pose error
   (Gauss-Markov position error: SPS 1.5 m / 60 s, RTK 0.02 m / 10 s; in the drive's GNSS
   outage an INS-like drift and a "lost" covariance), i.e. independent of the georeference
   node. Map metrics against the truth mesh for the mapped and the raw map.
3. ``gnss_free``: the same drive's raw sensor-frame scans, pure LiDAR odometry
   (constant-velocity deskew from the point times) vs KISS-ICP (its own deskew) on the
   same scans: drift (KITTI-style, % of segment length) and time per scan.

KISS-ICP is not a package dependency: install it in the benchmark's environment
(``pip install kiss-icp``); without it the KISS columns are reported as missing.

Usage: ``python -m bench.bench_mapping [--drive DIR] [--duration 40] [--quick]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"


def _kiss(max_range: float, deskew: bool = True):
    """A KISS-ICP pipeline (None when kiss-icp is not installed)."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        return None
    cfg = KISSConfig()
    cfg.data.max_range = max_range
    cfg.data.min_range = 2.0
    cfg.data.deskew = deskew
    cfg.mapping.voxel_size = max_range / 100.0  # KISS-ICP's own default for a dataset
    cfg.registration.max_num_threads = 1  # one thread, as ours (0 would use every core)
    return KissICP(cfg)


# ---------------------------------------------------------------------- 1. timing
def bench_timing(n_scans: int) -> dict:
    from lidar_registration.mapping import MapBuildingConfig, Mapper
    from lidar_registration.mapping_synthetic import cast_scan, mesh_to_scene, street_scene
    from lidar_registration.se3 import make_T

    out = {}
    scene = mesh_to_scene(street_scene(length_m=n_scans + 60.0, seed=11))
    for model, max_range in (("vlp16", 100.0), ("hdl64", 120.0)):
        rng = np.random.default_rng(0)
        poses = [make_T(Rotation.from_euler("z", 0.02 * np.sin(i / 10)),
                        [10.0 + i, 0.5 * np.sin(i / 15), 1.8]) for i in range(n_scans)]
        scans = [cast_scan(scene, T, model, rng=rng) for T in poses]
        mapper = Mapper(MapBuildingConfig())
        times = []
        # SPS position, a converged INS attitude (0.05 deg: below start_attitude_sigma_deg)
        cov = np.diag([1.5**2, 1.5**2, 2.0**2] + [np.deg2rad(0.05) ** 2] * 3)
        cpu = []
        for i, (T, s) in enumerate(zip(poses, scans, strict=True)):
            t0, c0 = time.perf_counter(), time.process_time()
            mapper.process(i * 100_000_000, s @ T[:3, :3].T + T[:3, 3], T, cov)
            times.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
        t_lo = []
        lo = Mapper(MapBuildingConfig(input_mode="sensor"))
        for i, s in enumerate(scans):
            t0 = time.perf_counter()
            lo.process(i * 100_000_000, s)
            t_lo.append((time.perf_counter() - t0) * 1e3)
        row = {"points_per_scan": float(np.mean([len(s) for s in scans])),
               "ours_georef_ms_mean": float(np.mean(times[3:])),
               "ours_georef_ms_median": float(np.median(times[3:])),
               "ours_georef_cpu_ms_mean": float(np.mean(cpu[3:])),
               "ours_lidar_odometry_ms_mean": float(np.mean(t_lo[3:]))}
        kiss = _kiss(max_range, deskew=False)  # the synthetic scans are motion-free
        if kiss is not None:
            tk = []
            for s in scans:
                t0 = time.perf_counter()
                kiss.register_frame(s, np.zeros(len(s)))
                tk.append((time.perf_counter() - t0) * 1e3)
            row["kiss_icp_ms_mean"] = float(np.mean(tk[3:]))
            row["kiss_icp_ms_median"] = float(np.median(tk[3:]))
        out[model] = row
    return out


# ---------------------------------------------------------------------- drive data
def _simulate(out_dir: Path, duration: float, seed: int) -> Path:
    if not (out_dir / "truth" / "scenario.json").exists():
        cmd = [sys.executable, "-m", "lidar_registration.cli", "simulate", "--scenario",
               "urban", "--sensor", "vlp16", "--duration", str(duration), "--seed",
               str(seed), "--gnss-grade", "sps", "--out", str(out_dir)]
        subprocess.run(cmd, check=True, cwd=REPO)
    return out_dir


def _load_scans(drive: Path, truth, max_scans: int | None):
    """Raw scans: (header stamp, points_lidar (N,3), point stamps true clock (N,))."""
    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.msgs import stamp_to_ns

    bag = next(p for p in sorted(drive.glob("*.mcap")))
    scans = []
    for bm in BagReader(bag).messages(topics=["/points"]):
        msg = bm.message()
        arr = np.array(pc2.read_points(msg), copy=True).reshape(-1)
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        t = pc2.point_stamps_ns(msg, arr).stamps_ns + truth.lidar_clock_offset_ns
        ok = np.isfinite(xyz).all(axis=1)
        scans.append((stamp_to_ns(msg.header.stamp), xyz[ok], t[ok]))
        if max_scans and len(scans) >= max_scans:
            break
    return scans


def _gauss_markov(n: int, sigma: np.ndarray, tau_s: float, dt_s: float, rng) -> np.ndarray:
    a = np.exp(-dt_s / tau_s)
    b = np.zeros((n, 3))
    b[0] = rng.normal(0, 1, 3) * sigma
    for i in range(1, n):
        b[i] = a * b[i - 1] + np.sqrt(1 - a * a) * sigma * rng.normal(size=3)
    return b


def bench_anchored(scans, truth, grade: str, surface: np.ndarray, seed: int = 0) -> dict:
    """Mapper on truth-georeferenced clouds + synthetic GNSS/INS pose error."""
    from lidar_registration.evaluation.mapping import map_figures, mesh_scene
    from lidar_registration.mapping import MapBuildingConfig, Mapper
    rng = np.random.default_rng(seed)
    n = len(scans)
    if grade == "sps":
        sig, tau, cov_d = np.array([1.5, 1.5, 2.5]), 60.0, [1.5, 1.5, 2.5]
    else:
        sig, tau, cov_d = np.array([0.015, 0.015, 0.03]), 10.0, [0.02, 0.02, 0.04]
    bias = _gauss_markov(n, sig, tau, 0.1, rng)
    att = _gauss_markov(n, np.deg2rad([0.01, 0.01, 0.03]), 30.0, 0.1, rng)
    cov_good = np.diag([c**2 for c in cov_d] + [np.deg2rad(0.05) ** 2] * 3)
    cov_lost = np.diag([20.0**2] * 3 + [np.deg2rad(0.5) ** 2] * 3)
    mapper = Mapper(MapBuildingConfig())
    raw, T_est, T_tru, t_ms = [], [], [], []
    drift = np.zeros(3)
    for k, (stamp, pts_l, t_pts) in enumerate(scans):
        R, t = truth.pose_at(t_pts, "lidar")
        p_true = R.apply(pts_l) + t
        T_mb = truth.T_map(np.array([stamp + truth.lidar_clock_offset_ns]), "base")[0]
        outage = bool(truth.in_outage(np.array([stamp + truth.lidar_clock_offset_ns]))[0])
        if outage:  # INS dead reckoning: a drift growing 0.3 m/s horizontally
            drift += np.array([0.03, -0.02, 0.0])
        else:
            drift *= 0.0
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(att[k]).as_matrix()
        c = T_mb[:3, 3]
        E[:3, 3] = c - E[:3, :3] @ c + bias[k] + drift
        p_geo = p_true @ E[:3, :3].T + E[:3, 3]
        T_prior = E @ T_mb
        t0 = time.perf_counter()
        rec = mapper.process(stamp, p_geo, T_prior, cov_lost if outage else cov_good)
        t_ms.append((time.perf_counter() - t0) * 1e3)
        raw.append(p_geo[::10])
        T_est.append(rec.T_map_base)
        T_tru.append(T_mb)
    mesh, _ = truth.scene_mesh()
    scene = mesh_scene(mesh)
    out = {"scans": n, "ms_per_scan_mean": float(np.mean(t_ms[5:]))}
    out["mapped"] = map_figures(mapper.points(), scene, truth, surface)
    out["raw"] = map_figures(np.concatenate(raw), scene, truth)
    out["relative_improvement"] = (out["raw"]["relative_rmse_m"]
                                   / max(out["mapped"]["relative_rmse_m"], 1e-9))
    e = np.linalg.norm(np.stack(T_est)[:, :3, 3] - np.stack(T_tru)[:, :3, 3], axis=1)
    out["mapped_ate_rmse_m"] = float(np.sqrt(np.mean(e**2)))
    out["raw_ate_rmse_m"] = float(np.sqrt(np.mean(np.sum(
        (bias + 0.0) ** 2, axis=1))))
    out["summary"] = {k: v for k, v in mapper.summary().items() if k != "outages"}
    out["outages"] = mapper.summary()["outages"]
    return out


def bench_gnss_free(scans, truth) -> dict:
    """Pure LiDAR odometry (ours, CV deskew) vs KISS-ICP on the raw scans."""
    from lidar_registration.evaluation.mapping import drift_percent
    from lidar_registration.mapping import MapBuildingConfig, Mapper

    # pose at the END of each sweep: what both pipelines estimate after deskewing to it
    ends = np.array([s[2].max() for s in scans])
    T_true = truth.T_map(ends, "lidar")
    out = {"scans": len(scans)}
    mapper = Mapper(MapBuildingConfig(input_mode="sensor"))
    T_ours, t_ours = [], []
    for stamp, pts, t in scans:
        frac = (t - t.min()) / max(float(t.max() - t.min()), 1.0)
        t0 = time.perf_counter()
        rec = mapper.process(stamp, pts, point_fractions=frac)
        t_ours.append((time.perf_counter() - t0) * 1e3)
        T_ours.append(rec.T_map_base)
    dp, per = drift_percent(np.stack(T_ours), T_true)
    out["ours"] = {"drift_percent": dp, "drift_by_length": per,
                   "ms_per_scan_mean": float(np.mean(t_ours[5:])),
                   "modes": mapper.summary()["modes"]}
    kiss = _kiss(100.0)
    if kiss is not None:
        T_k, t_k = [], []
        for _stamp, pts, t in scans:
            ts = (t - t.min()) / max(float(t.max() - t.min()), 1.0)
            t0 = time.perf_counter()
            kiss.register_frame(pts, ts)
            t_k.append((time.perf_counter() - t0) * 1e3)
            T_k.append(kiss.last_pose.copy())
        dk, perk = drift_percent(np.stack(T_k), T_true)
        out["kiss_icp"] = {"drift_percent": dk, "drift_by_length": perk,
                           "ms_per_scan_mean": float(np.mean(t_k[5:]))}
    else:
        out["kiss_icp"] = "not installed (pip install kiss-icp in this environment)"
    out["distance_m"] = float(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).sum())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", type=Path, default=None,
                    help="simulated drive folder (default: simulate one into /tmp)")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--timing-scans", type=int, default=60)
    ap.add_argument("--max-scans", type=int, default=None)
    ap.add_argument("--skip-drive", action="store_true",
                    help="timing only; the drive parts of an existing results file are kept")
    args = ap.parse_args(argv)
    from lidar_registration.evaluation.truth import load_truth

    res: dict = {}
    old = RESULTS / "bench_mapping.json"
    if args.skip_drive and old.exists():
        res = json.loads(old.read_text())
    res["kiss_icp_available"] = _kiss(100.0) is not None
    # the machine may be shared: the load average next to the timing
    res["timing_loadavg_1min"] = [round(os.getloadavg()[0], 2)]
    res["timing"] = bench_timing(args.timing_scans)
    res["timing_loadavg_1min"].append(round(os.getloadavg()[0], 2))
    if not args.skip_drive:
        drive = args.drive or _simulate(Path(f"/tmp/bench_mapping_urban_{args.seed}"),
                                        args.duration, args.seed)
        truth = load_truth(drive / "truth")
        scans = _load_scans(drive, truth, args.max_scans)
        res["drive"] = str(drive)
        from lidar_registration.evaluation.mapping import truth_surface

        surface = truth_surface(truth)
        res["sps"] = bench_anchored(scans, truth, "sps", surface)
        res["rtk"] = bench_anchored(scans, truth, "rtk", surface)
        res["gnss_free"] = bench_gnss_free(scans, truth)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "bench_mapping.json").write_text(json.dumps(res, indent=2, default=float))
    print("map update per scan (ms, one thread)")
    print(f"{'sensor':8s} {'points':>8s} {'ours georef':>12s} {'ours LO':>9s} {'KISS-ICP':>9s}")
    for model, row in res["timing"].items():
        print(f"{model:8s} {row['points_per_scan']:8.0f} {row['ours_georef_ms_mean']:12.1f} "
              f"{row['ours_lidar_odometry_ms_mean']:9.1f} "
              f"{row.get('kiss_icp_ms_mean', float('nan')):9.1f}")
    for grade in ("sps", "rtk"):
        if grade in res:
            r = res[grade]
            print(f"{grade}: mapped rel {r['mapped']['relative_rmse_m']:.3f} m abs "
                  f"{r['mapped']['cloud_to_mesh_rmse_m']:.3f} m | raw rel "
                  f"{r['raw']['relative_rmse_m']:.3f} abs {r['raw']['cloud_to_mesh_rmse_m']:.3f}"
                  f" | x{r['relative_improvement']:.1f} | {r['ms_per_scan_mean']:.1f} ms/scan")
    if "gnss_free" in res:
        g = res["gnss_free"]
        k = g["kiss_icp"]
        ks = (f"KISS-ICP {k['drift_percent']:.2f} % {k['ms_per_scan_mean']:.1f} ms"
              if isinstance(k, dict) else str(k))
        print(f"GNSS-free {g['distance_m']:.0f} m: ours {g['ours']['drift_percent']:.2f} % "
              f"{g['ours']['ms_per_scan_mean']:.1f} ms | {ks}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
