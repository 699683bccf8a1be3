"""``lidar-registration calibrate``: lever arm, boresight (and clock offset) from control points.

Inputs: control points (``--control-points FILE`` or the simulator's
``TRUTH/control_points.json`` via ``--truth``), a trajectory ``T_map_base`` (``--trajectory``
TUM: a run's ``trajectory.tum`` or the truth's ``poses_base.tum``; default the truth's),
the starting calibration (``--initial``, e.g. the nominal YAML). With ``--bag`` the targets
are measured in the bag's clouds: each plate's high-intensity returns near its predicted
position, either every return as a point-to-plane equation against the surveyed plate plane
(``--observations planes``, default) or one centroid per plate and static scene
(``centroids``); without it the simulator's exact centroids are used (a check of the
adjustment only, not what a user has). ``--skip-scenes`` drops static scenes, ``--pose-sigma``
(and the run's ``trajectory.csv``) give the trajectory's own uncertainty, propagated into the
reported sigmas; ``--scene-poses`` adjusts each scene's pose error with that prior (random
effects). Writes the calibration YAML (DEVELOPING.md keys) with an ``adjustment`` section
(sigmas, 6 x 6 covariance, residuals). ``--combine`` instead combines the YAMLs of
independent sessions (repeated calibration drives) by their covariances.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--control-points", default=None, help="control_points.json")
    parser.add_argument("--truth", default=None,
                        help="simulator truth folder (control points, origin, poses)")
    parser.add_argument("--trajectory", default=None,
                        help="TUM trajectory T_map_base (default: TRUTH/poses_base.tum)")
    parser.add_argument("--initial", default=None, help="starting calibration YAML")
    parser.add_argument("--bag", default=None,
                        help="measure the observations from this bag's clouds (point_indices)")
    parser.add_argument("--points-topic", default="/points")
    parser.add_argument("--min-intensity", type=float, default=180.0,
                        help="target returns: intensity threshold (retro-reflective plates)")
    parser.add_argument("--gate", type=float, default=1.0,
                        help="target returns: radius (m) around the predicted target centre")
    parser.add_argument("--observations", choices=("planes", "centroids"), default="planes",
                        help="with --bag: every plate return as a point-to-plane equation "
                             "(planes, default) or one centroid per plate and scene")
    parser.add_argument("--range-sigma", type=float, default=0.015,
                        help="planes: a-priori sigma (m) of a return's point-to-plane distance")
    parser.add_argument("--skip-scenes", default="",
                        help="with --bag: comma-separated indices of static scenes (0 = the "
                             "first; scenes are runs of observed scans < 1 s apart) not to use, "
                             "e.g. one whose trajectory is poor (an outage next to it)")
    parser.add_argument("--pose-sigma", type=float, nargs=3, default=None,
                        metavar=("H_M", "V_M", "ATT_DEG"),
                        help="trajectory uncertainty per scene (horizontal, vertical, "
                             "attitude 1-sigma), propagated into the reported sigmas; the "
                             "larger of it and the run's trajectory.csv sigmas is used. "
                             "Default: trajectory.csv next to --trajectory when present")
    parser.add_argument("--scene-poses", action="store_true",
                        help="adjust each scene's trajectory pose error (6 parameters per "
                             "scene, prior = the pose sigma: --pose-sigma / trajectory.csv) "
                             "together with the calibration (random effects)")
    parser.add_argument("--pose-correlation", type=float, default=0.0, metavar="RHO",
                        help="with --scene-poses: correlation (0 <= rho < 1) of the "
                             "trajectory's pose error between the scenes of one drive")
    parser.add_argument("--clock-offset", action="store_true",
                        help="also estimate the LiDAR clock offset (needs motion)")
    parser.add_argument("--robust", action="store_true", help="soft-L1 loss (outliers)")
    parser.add_argument("--combine", nargs="+", default=None, metavar="CAL_YAML",
                        help="instead of adjusting: combine the calibration YAMLs of "
                             "independent sessions (repeated calibration drives) by their "
                             "covariances, with a consistency test")
    parser.add_argument("--out", required=True, help="output calibration YAML")


def _measure_from_bag(bag: str, topic: str, doc: dict, traj, initial, min_intensity: float,
                      gate_m: float, planes: bool = False, skip_scenes=()) -> dict:
    """Measure each target in the scans (what a user has, not the truth).

    For every scan that the control file lists as observing a target, the target's returns
    are segmented like a user would: intensity >= ``min_intensity`` (retro-reflective plate)
    within ``gate_m`` of the target's surveyed centre predicted into the LiDAR frame by the
    trajectory and the initial calibration. ``planes``: all these returns, per scan
    (``plane_observations``: stamp, target, points), each later one point-to-plane
    equation. Else their centroid (noisy measured points) is averaged over the consecutive
    static scans of one scene: one observation per target and scene, ``p_lidar`` + the
    mean stamp. Scans of the scenes in ``skip_scenes`` are not used.
    """
    import numpy as np

    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.msgs import stamp_to_ns

    targets = {int(t["id"]): t for t in doc.get("targets", [])}
    listed = {}
    for o in doc.get("observations", []):
        listed.setdefault(int(o["stamp_ns"]), set()).add(int(o["target_id"]))
    # scenes: runs of consecutive observed scans (one static stop each)
    stamps = sorted(listed)
    scene_of, scene = {}, 0
    for i, st in enumerate(stamps):
        if i and st - stamps[i - 1] > 1_000_000_000:
            scene += 1
        scene_of[st] = scene
    R_b = initial.R_base_lidar
    a = np.asarray(initial.lever_arm_m, float)
    off = int(round(initial.lidar_clock_offset_s * 1e9))
    per = []                                   # (stamp, target, centroid, n)
    for bm in BagReader(bag).messages(topics=[topic]):
        c = bm.message()
        st = stamp_to_ns(c.header.stamp)
        if st not in listed or scene_of[st] in skip_scenes \
                or not traj.covers(np.array([st + off])).all():
            continue
        arr = pc2.read_points(c)
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(float)
        inten = np.asarray(arr["intensity"], float) if "intensity" in arr.dtype.names \
            else np.full(len(xyz), np.inf)
        rot, tr, _ = traj.interpolate(np.array([st + off]))
        for tid in sorted(listed[st]):
            if tid not in targets:
                continue
            c_map = np.asarray(targets[tid]["center_enu"], float)
            c_l = R_b.T @ (rot.inv().apply(c_map - tr[0])[0] - a)
            sel = (np.linalg.norm(xyz - c_l, axis=1) <= gate_m) & (inten >= min_intensity)
            sel &= np.isfinite(xyz).all(axis=1)
            if np.count_nonzero(sel) >= 3:
                per.append((st, tid, xyz[sel], int(np.count_nonzero(sel))))
    if planes:
        out = dict(doc)
        out["observations"] = []
        out["plane_observations"] = [{"stamp_ns": int(st), "target_id": int(tid),
                                      "scene": scene_of[st], "points_lidar": pts.tolist()}
                                     for st, tid, pts, _n in per]
        return out
    # Average per target over each run of consecutive observed scans (one static scene).
    groups = {}
    for st, tid, pts, n in per:
        groups.setdefault((scene_of[st], tid), []).append((st, pts.mean(axis=0), n))
    obs = []
    for (sc, tid), items in sorted(groups.items()):
        obs.append({"stamp_ns": int(np.mean([it[0] for it in items])), "target_id": tid,
                    "scene": sc, "n_scans": len(items),
                    "n_points": int(sum(it[2] for it in items)),
                    "p_lidar": np.mean([it[1] for it in items], axis=0).tolist()})
    out = dict(doc)
    out["observations"] = obs
    return out


def _pose_sigma(given, csv_path: Path):
    """The per-scene trajectory sigma for the adjustment: ``f(stamp_ns) -> (6,)`` [E, N, U
    (m), attitude E, N, U (deg)] from trajectory.csv (nearest epoch) floored by ``given``
    (horizontal, vertical, attitude), or the given values alone, or None."""
    import numpy as np

    from lidar_registration.georeference_products import read_trajectory_sigmas

    floor = np.zeros(6) if given is None else np.array([given[0], given[0], given[1],
                                                        given[2], given[2], given[2]], float)
    if csv_path.exists():
        st, sig = read_trajectory_sigmas(csv_path)
        if len(st):
            def at(t_ns: int) -> np.ndarray:
                i = int(np.clip(np.searchsorted(st, t_ns), 0, len(st) - 1))
                return np.maximum(sig[i], floor)
            return at
    return None if given is None else floor


def _combine(files: list[str], out_path: str) -> int:
    """``--combine``: the weighted mean of independent sessions' calibrations."""
    import numpy as np
    import yaml

    from lidar_registration.calibration import combine_sessions

    vals, covs, docs = [], [], []
    for f in files:
        try:
            d = yaml.safe_load(Path(f).read_text())
            c = d["adjustment"]["covariance_lever_m_boresight_deg"]
            vals.append(np.r_[d["lever_arm_m"], d["boresight_rpy_deg"]].astype(float))
            covs.append(np.asarray(c, float).reshape(6, 6))
            docs.append(d)
        except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
            print(f"calibrate --combine: {f}: not a calibrate result with a covariance "
                  f"({type(exc).__name__}: {exc})", file=sys.stderr)
            return 2
    try:
        comb = combine_sessions(np.array(vals), np.array(covs))
    except ValueError as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 2
    x, sig = comb["value"], comb["sigma"]
    out_doc = {k: docs[0][k] for k in ("gnss_lever_arm_m", "lidar_clock_offset_s",
                                       "odom_scale") if k in docs[0]}
    out_doc = {"lever_arm_m": [float(v) for v in x[:3]],
               "boresight_rpy_deg": [float(v) for v in x[3:]], **out_doc}
    out_doc["combination"] = {
        "sessions": [str(f) for f in files],
        "sigma": {"lever_arm_m": [float(v) for v in sig[:3]],
                  "boresight_rpy_deg": [float(v) for v in sig[3:]]},
        "sigma_formal": {"lever_arm_m": [float(v) for v in comb["sigma_formal"][:3]],
                         "boresight_rpy_deg": [float(v) for v in comb["sigma_formal"][3:]]},
        "chi2": comb["chi2"], "dof": comb["dof"], "variance_factor": comb["variance_factor"],
        "covariance_lever_m_boresight_deg": [[float(v) for v in r]
                                             for r in comb["covariance"]],
        "session_minus_mean": [[round(float(v), 6) for v in r] for r in comb["residuals"]]}
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# lidar-registration calibrate --combine: {len(files)} sessions\n"
                   + yaml.safe_dump(out_doc, sort_keys=False, default_flow_style=None))
    print(f"combined {len(files)} sessions (chi2 {comb['chi2']:.1f} on {comb['dof']} dof, "
          f"variance factor {comb['variance_factor']:.2f}):")
    for i, ax in enumerate("xyz"):
        print(f"  lever_arm {ax}: {x[i]:+.4f} m  +- {sig[i]:.4f}")
    for i, ax in enumerate(("roll", "pitch", "yaw")):
        print(f"  boresight {ax}: {x[3 + i]:+.4f} deg  +- {sig[3 + i]:.4f}")
    print(f"wrote {out}")
    return 0


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import yaml

    if args.combine:
        return _combine(args.combine, args.out)

    from lidar_registration.calibration import (
        ControlObservations,
        PlaneObservations,
        calibrate,
    )
    from lidar_registration.georeference import CalibrationConfig, load_calibration_yaml
    from lidar_registration.georeference_products import read_trajectory_tum
    from lidar_registration.se3 import PoseTrajectory

    truth = Path(args.truth) if args.truth else None
    if truth is not None and (truth / "truth").is_dir():
        truth = truth / "truth"
    cp = Path(args.control_points) if args.control_points else (
        truth / "control_points.json" if truth else None)
    if cp is None or not cp.exists():
        print("calibrate: no control points (--control-points or --truth)", file=sys.stderr)
        return 2
    traj_path = Path(args.trajectory) if args.trajectory else (
        truth / "poses_base.tum" if truth else None)
    if traj_path is None or not traj_path.exists():
        print("calibrate: no trajectory (--trajectory or --truth)", file=sys.stderr)
        return 2
    doc = json.loads(cp.read_text())
    frame, stamps, T = read_trajectory_tum(traj_path)
    if frame is not None and truth is not None:
        from lidar_registration.geodesy import Datum, LocalFrame

        o = json.loads((truth / "scenario.json").read_text())["origin"]
        target = LocalFrame(Datum(o["lat_deg"], o["lon_deg"], o["h_m"]))
        if target != frame:
            T[:, :3, 3] = frame.convert_to(target, T[:, :3, 3])
    stamps, idx = np.unique(stamps, return_index=True)
    traj = PoseTrajectory.from_matrices(stamps, T[idx])
    initial = load_calibration_yaml(args.initial) if args.initial else CalibrationConfig()
    try:
        skip = {int(v) for v in args.skip_scenes.split(",") if v.strip()}
    except ValueError:
        print(f"calibrate: --skip-scenes {args.skip_scenes!r}: comma-separated integers",
              file=sys.stderr)
        return 2
    if args.bag:
        doc = _measure_from_bag(args.bag, args.points_topic, doc, traj, initial,
                                args.min_intensity, args.gate,
                                planes=args.observations == "planes", skip_scenes=skip)
    pose_sigma = _pose_sigma(args.pose_sigma, traj_path.with_name("trajectory.csv"))
    if not args.range_sigma > 0:
        print("calibrate: --range-sigma must be > 0", file=sys.stderr)
        return 2
    if args.scene_poses and pose_sigma is None:
        print("calibrate: --scene-poses needs --pose-sigma or the run's trajectory.csv",
              file=sys.stderr)
        return 2
    obs = ControlObservations.from_json(doc)
    planes = PlaneObservations.from_json(doc, sigma_m=args.range_sigma)
    try:
        res = calibrate(obs, traj, initial, estimate_clock_offset=args.clock_offset,
                        loss="soft_l1" if args.robust else "linear", planes=planes,
                        pose_sigma=pose_sigma, scene_poses=args.scene_poses,
                        pose_correlation=args.pose_correlation)
    except ValueError as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    d = res.as_yaml_dict()
    header = (f"# lidar-registration calibrate: {res.n_observations} observations, "
              f"{res.n_plane_points} plane points, residual rms {res.rms_m:.4f} m\n")
    out.write_text(header + yaml.safe_dump(d, sort_keys=False, default_flow_style=None))
    c, s = res.calibration, res.sigma
    s0 = f"s0 {res.s0:.2f} (x a-priori sigma)" if res.n_plane_points else \
        f"s0 {res.s0 * 1000:.1f} mm"
    print(f"calibration from {res.n_observations} control observations and "
          f"{res.n_plane_points} plane points (residual rms {res.rms_m * 1000:.1f} mm, {s0}):")
    for i, ax in enumerate("xyz"):
        print(f"  lever_arm {ax}: {c.lever_arm_m[i]:+.4f} m  +- {s['lever_arm_m'][i]:.4f}")
    for i, ax in enumerate(("roll", "pitch", "yaw")):
        print(f"  boresight {ax}: {c.boresight_rpy_deg[i]:+.4f} deg  +- "
              f"{s['boresight_rpy_deg'][i]:.4f}")
    if "lidar_clock_offset_s" in s:
        print(f"  clock offset: {c.lidar_clock_offset_s * 1e3:+.3f} ms  +- "
              f"{s['lidar_clock_offset_s'] * 1e3:.3f}")
    if res.scene_corrections is not None:
        for k, row in enumerate(res.scene_corrections):
            print(f"  scene {k} pose correction: {row[0]:+.4f} {row[1]:+.4f} {row[2]:+.4f} m, "
                  f"{row[3]:+.4f} {row[4]:+.4f} {row[5]:+.4f} deg (base x, y, z)")
    print(f"wrote {out}")
    return 0
