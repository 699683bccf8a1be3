"""Obstacle metrics: detection recall / precision, ground accuracy, track velocity error.

Reads the run's ``obstacles.json`` (per frame detections and tracks, written by the
obstacle_detection node's ``finalize``) and ``output.mcap`` (the raw ``/points``
scans), and the simulator truth. Figures (all dotted names ``obstacles.*``):

- ``recall``: true objects (``objects.json``) inside the detection grid (and within
  50 m) with at least ``MIN_RETURNS`` LiDAR returns in the fused window (the sum of
  their ``n_returns`` over the fused scans), matched one-to-one to a detection; also
  per class and motion (``recall.car.static``, ``recall.pedestrian.moving``, ...);
  ``recall_newest5`` (and ``_strict``): the same over the objects that also have at
  least ``MIN_RETURNS_NEWEST`` (5) returns in the evaluated (newest) scan, a tighter
  reading of "at least a few returns";
- ``precision``: detections that match any true object, over detections that match an
  object or hit nothing real. A detection is *matched* when its centre is within
  ``1 m`` of the true centre, or the ground-plane IoU of the two oriented boxes is
  ``>= 0.3``, or (a partial view: a sparse sensor sees the rear of a car) at least
  half of the detection's footprint lies inside the true box. ``recall_strict`` /
  ``precision_strict`` use only the first two criteria. A moving object's returns
  were measured anywhere within the last sweep (deskewing assumes a static world),
  so its box for matching is stretched backwards along its velocity by the distance
  it moves in one sweep (0.1 s: 1.1 m at 11 m/s). Detections on static
  structure (poles, barriers, building parts: truth hits labelled static inside the
  box) are what the method reports by design ("poles, barriers and building parts
  are kept as objects"): they are counted in ``static_detections`` and are neither
  true nor false positives;
- ``ground_accuracy``: per-point ground / non-ground against the truth labels (0 =
  ground). The published ``points/ground`` / ``points/obstacles`` do not keep the
  input order, so the evaluator re-runs the library's ground classifier
  (:func:`lidar_registration.ground.classify_ground`, the run's effective
  ``obstacle_detection`` parameters, the node's ground prior from ``base_height_m`` and
  ``/tf_static``) on every raw scan of ``output.mcap``, whose point order is the truth
  order; this is single-scan accuracy (the node classifies fused clouds with the same
  code), over the whole scan (the node classifies only the grid's extent), with the
  scan's ring/layer field for the occluder test. ``ground_accuracy_min`` is the worst
  scan;
- ``velocity_rmse_mps``: tracked moving true objects (confirmed tracks matched to a
  moving object), the track's horizontal velocity against the true velocity, in
  ENU. A track in ``map`` is compared directly; in ``odom`` the odom axes are taken
  as ENU (the simulator's odometry starts aligned with the map); in the vehicle frame
  (no ego pose) the relative velocity is rotated to ENU and the true ego velocity
  added. Also ``velocity_rmse_mps.car`` and ``speed_error_median_mps``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from lidar_registration.evaluation.truth import LABEL_GROUND, LABEL_OBJECT_BASE, LABEL_STATIC

__all__ = ["box_corners", "box_iou", "compute", "match_detections"]

log = logging.getLogger(__name__)

MIN_RETURNS = 10
MIN_RETURNS_NEWEST = 5
MAX_RANGE_M = 50.0
CENTER_TOL_M = 1.0
IOU_MIN = 0.3
INSIDE_MIN = 0.5


def box_corners(cx: float, cy: float, length: float, width: float, yaw: float) -> np.ndarray:
    """(4, 2) counter-clockwise corners of an oriented rectangle."""
    c, s = np.cos(yaw), np.sin(yaw)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return half @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _clip(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: convex polygon ``subject`` clipped by convex CCW ``clip``."""
    out = subject
    for i in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])
        new = []
        for j in range(len(out)):
            p, q = out[j], out[(j + 1) % len(out)]
            sp, sq = side[j], side[(j + 1) % len(out)]
            if sp >= 0:
                new.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                new.append(p + t * (q - p))
        out = np.array(new).reshape(-1, 2)
    return out


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def box_iou(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """``(IoU, intersection / area(a))`` of two oriented rectangles given by corners."""
    inter = _area(_clip(a, b))
    area_a, area_b = _area(a), _area(b)
    union = area_a + area_b - inter
    return (inter / union if union > 0 else 0.0), (inter / area_a if area_a > 0 else 0.0)


def match_detections(dets: list[dict], truths: list[dict], strict: bool = False
                     ) -> np.ndarray:
    """(D, T) bool: detection d matches truth t (centre, IoU or, unless strict, inside).

    ``dets``/``truths``: dicts with ``xy`` (2,), ``lw`` (2,), ``yaw`` (ENU); a truth may
    carry ``xy_sweep``/``lw_sweep``: its box over the last sweep (a moving object).
    """
    ok = np.zeros((len(dets), len(truths)), dtype=bool)
    for i, d in enumerate(dets):
        # a degenerate (one-line) detection still has a footprint of a few centimetres
        cd = box_corners(*d["xy"], max(d["lw"][0], 0.1), max(d["lw"][1], 0.1), d["yaw"])
        for j, t in enumerate(truths):
            dist = float(np.hypot(*(np.asarray(d["xy"]) - t["xy"])))
            if dist <= CENTER_TOL_M:
                ok[i, j] = True
                continue
            xy, lw = t.get("xy_sweep", t["xy"]), t.get("lw_sweep", t["lw"])
            if np.hypot(*(np.asarray(d["xy"]) - xy)) <= CENTER_TOL_M:
                ok[i, j] = True
                continue
            if dist > 0.5 * (np.hypot(*lw) + np.hypot(*d["lw"])) + 1.5:
                continue
            ct = box_corners(*xy, *lw, t["yaw"])
            iou, inside = box_iou(cd, ct)
            ok[i, j] = iou >= IOU_MIN or (not strict and inside >= INSIDE_MIN)
    return ok


def _frame_kind(frame_id: str) -> str:
    return "base" if frame_id.strip("/") in ("base_link", "base", "base_footprint") else "lidar"


def _load_params(run_dir: Path) -> Any:
    from lidar_registration.obstacles import ObstacleDetectionConfig
    from lidar_registration.params import config_from_dict, load_params_file

    path = run_dir / "params_effective.yaml"
    if path.exists():
        try:
            flat = load_params_file(path, "obstacle_detection")
            known = {k: v for k, v in flat.items() if k not in ("use_sim_time", "output_dir")}
            return config_from_dict(ObstacleDetectionConfig, known)
        except Exception as exc:  # noqa: BLE001 - fall back to defaults, say so
            log.warning("obstacles: cannot read %s (%s): default parameters", path, exc)
    return ObstacleDetectionConfig()


def _ground_accuracy(run_dir: Path, truth: Any, cfg: Any) -> dict[str, float]:
    from lidar_registration.ground import classify_ground
    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import stamp_to_ns
    from lidar_registration.msgs.pointcloud2 import read_points, read_xyz

    bag = run_dir / "output.mcap"
    if not bag.exists():
        return {}
    topic = truth.topics.get("points", "/points") if isinstance(truth.topics, dict) else "/points"
    reader = BagReader(bag)
    if topic not in reader.topics():
        topic = "/points"
        if topic not in reader.topics():
            return {}
    correct = total = 0
    per_scan = []
    prior = _ground_prior(reader, cfg)
    for bm in reader.messages([topic]):
        msg = bm.message()
        k = truth.scan_index(stamp_to_ns(msg.header.stamp))
        if k is None:
            continue
        label = truth.label[truth.offsets[k]:truth.offsets[k + 1]]
        xyz, _mask = read_xyz(msg, skip_nans=False)
        if len(xyz) != len(label):
            continue
        ring = None
        if cfg.ground.occluder_height_m > 0.0:
            arr = read_points(msg).reshape(-1)
            names = arr.dtype.names or ()
            ring = next((np.asarray(arr[f]) for f in cfg.ring_fields if f in names), None)
        res = classify_ground(xyz, cfg.ground, sensor_height_m=prior, ring=ring)
        prior = 0.8 * prior + 0.2 * res.sensor_height_m
        v = res.valid
        good = int(np.count_nonzero(res.is_ground[v] == (label[v] == LABEL_GROUND)))
        correct += good
        total += int(np.count_nonzero(v))
        if np.count_nonzero(v):
            per_scan.append(good / np.count_nonzero(v))
    if total == 0:
        return {}
    return {"obstacles.ground_accuracy": correct / total,
            "obstacles.ground_accuracy_min": float(np.min(per_scan)),
            "obstacles.ground_scans": len(per_scan)}


def _ground_prior(reader: Any, cfg: Any) -> float:
    """The ground prior the node uses: ``base_height_m`` + z of the LiDAR in
    ``base_link`` (``/tf_static`` of the run) when ``base_height_m >= 0``, else
    ``ground.sensor_height_m``."""
    if cfg.base_height_m < 0.0 or "/tf_static" not in reader.topics():
        return cfg.ground.sensor_height_m
    from lidar_registration.msgs.convert import transform_to_matrix

    for bm in reader.messages(["/tf_static"]):
        for tf in bm.message().transforms:
            if (tf.header.frame_id.strip("/") == "base_link"
                    and tf.child_frame_id.strip("/") == "lidar"):
                return cfg.base_height_m + float(transform_to_matrix(tf.transform)[2, 3])
    return cfg.ground.sensor_height_m


def _truth_objects_at(truth: Any, stamp_true_ns: int, scan_k: int, n_fused: int,
                      dt_mid_ns: int) -> list[dict]:
    """True objects of scan ``scan_k`` (boxes at its sweep mid-time, the header stamp
    being the sweep start) moved to ``stamp_true_ns``, with windowed returns."""
    returns: dict[int, int] = {}
    for k in range(max(0, scan_k - n_fused + 1), scan_k + 1):
        for o in truth.objects(k):
            returns[o["id"]] = returns.get(o["id"], 0) + int(o.get("n_returns", 0))
    t_mid = int(truth.scan_stamps_ns[scan_k]) + int(truth.lidar_clock_offset_ns) + dt_mid_ns
    sweep_s = 2 * dt_mid_ns * 1e-9
    out = []
    for o in truth.objects(scan_k):
        v = np.asarray(o["velocity_enu"], float)
        c = np.asarray(o["center_enu"], float) + v * (stamp_true_ns - t_mid) * 1e-9
        lw = np.asarray(o["size_lwh"][:2], float)
        yaw = float(o["yaw_rad"])
        # the object's returns were measured anywhere within the last sweep: the box
        # used for matching covers its positions over that sweep (stretched backwards
        # along its velocity); centre, size and the reported velocity stay the true ones
        move = v[:2] * sweep_s
        cy, sy = np.cos(yaw), np.sin(yaw)
        lw_sweep = lw + np.abs([move @ [cy, sy], move @ [-sy, cy]])
        out.append({"id": o["id"], "class": o["class"], "moving": bool(o.get("moving")),
                    "center": c, "xy": c[:2], "lw": lw, "yaw": yaw, "velocity": v[:2],
                    "xy_sweep": c[:2] - 0.5 * move, "lw_sweep": lw_sweep,
                    "returns": returns.get(o["id"], 0),
                    "returns_newest": int(o.get("n_returns", 0))})
    return out


_HITS: dict = {}


def _static_fraction(truth: Any, scan_k: int, det: dict, T_frame_map: np.ndarray) -> tuple:
    """Truth hits of scan ``scan_k`` inside a detection box: (n static, n object, n)."""
    key = (id(truth), scan_k)
    if key not in _HITS:
        _HITS.clear()
        try:
            _HITS[key] = np.asarray(truth.hit_enu(scan_k), float)
        except Exception:  # noqa: BLE001 - truth without hit points
            return 0, 0, 0
    hits = _HITS[key]
    label = truth.label[truth.offsets[scan_k]:truth.offsets[scan_k + 1]]
    p = hits @ T_frame_map[:3, :3].T + T_frame_map[:3, 3]
    c, s = np.cos(det["yaw_frame"]), np.sin(det["yaw_frame"])
    d = p[:, :2] - det["center_frame"][:2]
    u, w = d @ [c, s], d @ [-s, c]
    inside = (np.abs(u) <= det["lw"][0] / 2 + 0.2) & (np.abs(w) <= det["lw"][1] / 2 + 0.2)
    inside &= label != LABEL_GROUND
    lab = label[inside]
    return (int(np.count_nonzero(lab == LABEL_STATIC)),
            int(np.count_nonzero(lab >= LABEL_OBJECT_BASE)), int(lab.size))


def compute(run_dir, truth) -> dict[str, Any]:
    """Obstacle metrics of ``run_dir`` against ``truth`` (see the module doc)."""
    run_dir = Path(run_dir)
    path = run_dir / "obstacles.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found (was obstacle_detection run?)")
    doc = json.loads(path.read_text())
    frames = doc.get("frames", [])
    grid = doc.get("grid", {"x_min_m": 0.0, "x_max_m": 50.0, "lateral_m": 10.0})
    cfg = _load_params(run_dir)
    out: dict[str, Any] = {}
    offset_ns = int(truth.lidar_clock_offset_ns)
    scan_stamps = np.asarray(truth.scan_stamps_ns, dtype=np.int64)
    period_ns = int(np.median(np.diff(scan_stamps))) if scan_stamps.size > 1 else 100_000_000
    n_truth = n_hit = n_hit_strict = 0
    n_truth5 = n_hit5 = n_hit5_strict = 0
    tp = fp = tp_strict = fp_strict = n_static = 0
    by_class_n: dict[str, int] = {}
    by_class_hit: dict[str, int] = {}
    vel_err: list[float] = []
    vel_err_car: list[float] = []
    speed_err: list[float] = []
    for rec in frames:
        stamp_true = int(rec["stamp_ns"]) + offset_ns
        k = int(np.argmin(np.abs(scan_stamps - int(rec["stamp_ns"]))))
        if abs(int(scan_stamps[k]) - int(rec["stamp_ns"])) > 2 * period_ns:
            continue
        kind = _frame_kind(rec.get("frame_id", "lidar"))
        try:
            T_map_frame = truth.T_map(np.array([stamp_true]), frame=kind)[0]
        except ValueError:
            continue
        T_frame_map = np.linalg.inv(T_map_frame)
        yaw_frame = float(np.arctan2(T_map_frame[1, 0], T_map_frame[0, 0]))
        objs = _truth_objects_at(truth, stamp_true, k, int(rec.get("n_fused_frames", 1)),
                                 period_ns // 2)
        dets = []
        for d in rec["detections"]:
            c = np.asarray(d["center"], float)
            cm = T_map_frame[:3, :3] @ c + T_map_frame[:3, 3]
            dets.append({"xy": cm[:2], "lw": np.asarray(d["size_lwh"][:2], float),
                         "yaw": float(d["yaw_rad"]) + yaw_frame, "track_id": d["track_id"],
                         "center_frame": c, "yaw_frame": float(d["yaw_rad"])})
        eligible = []
        for j, o in enumerate(objs):
            pf = T_frame_map[:3, :3] @ o["center"] + T_frame_map[:3, 3]
            if not (grid["x_min_m"] <= pf[0] <= grid["x_max_m"]
                    and abs(pf[1]) <= grid["lateral_m"]):
                continue
            if np.hypot(pf[0], pf[1]) > MAX_RANGE_M or o["returns"] < MIN_RETURNS:
                continue
            eligible.append(j)
        m = match_detections(dets, objs)
        ms = match_detections(dets, objs, strict=True)
        # the tighter reading of "a few returns": also >= 5 in the evaluated (newest) scan
        el5 = [j for j in eligible if objs[j]["returns_newest"] >= MIN_RETURNS_NEWEST]
        n_truth5 += len(el5)
        for mat, strict in ((m, False), (ms, True)):
            if el5:
                sub5 = mat[:, el5]
                r5, c5 = linear_sum_assignment(~sub5)
                h5 = int(np.count_nonzero(sub5[r5, c5]))
                if strict:
                    n_hit5_strict += h5
                else:
                    n_hit5 += h5
        for mat, strict in ((m, False), (ms, True)):
            sub = mat[:, eligible] if eligible else np.zeros((len(dets), 0), bool)
            hits = 0
            if sub.size:
                rows, cols = linear_sum_assignment(~sub)
                ok = sub[rows, cols]
                hits = int(np.count_nonzero(ok))
                if not strict:
                    for c in cols[ok]:
                        o = objs[eligible[c]]
                        key = f"{o['class']}.{'moving' if o['moving'] else 'static'}"
                        by_class_hit[key] = by_class_hit.get(key, 0) + 1
            if strict:
                n_hit_strict += hits
            else:
                n_hit += hits
        n_truth += len(eligible)
        for j in eligible:
            key = f"{objs[j]['class']}.{'moving' if objs[j]['moving'] else 'static'}"
            by_class_n[key] = by_class_n.get(key, 0) + 1
        # precision: matched to any true object; else static structure or false
        for i, d in enumerate(dets):
            if m[i].any():
                tp += 1
            if ms[i].any():
                tp_strict += 1
            if m[i].any() and ms[i].any():
                continue
            n_st, n_obj, n_in = _static_fraction(truth, k, d, T_frame_map)
            is_static = n_in > 0 and n_st >= max(2, 0.3 * n_in) and n_st >= n_obj
            if not m[i].any():
                if is_static:
                    n_static += 1
                else:
                    fp += 1
            if not ms[i].any() and not is_static:
                fp_strict += 1
        # velocity of confirmed tracks matched to moving objects
        tracks = {t["id"]: t for t in rec.get("tracks", [])}
        for i, d in enumerate(dets):
            t = tracks.get(d["track_id"])
            if t is None or not t.get("confirmed"):
                continue
            js = [j for j in np.flatnonzero(m[i]) if objs[j]["moving"]]
            if not js:
                continue
            j = min(js, key=lambda jj: np.hypot(*(objs[jj]["xy"] - d["xy"])))
            v = np.asarray(t["velocity"], float)
            if not rec.get("tracking_fixed"):
                v = _relative_to_enu(truth, v, T_map_frame, stamp_true, kind)
            err = float(np.hypot(*(v - objs[j]["velocity"])))
            vel_err.append(err)
            speed_err.append(abs(float(np.hypot(*v)) - float(np.hypot(*objs[j]["velocity"]))))
            if objs[j]["class"] == "car":
                vel_err_car.append(err)
    out["obstacles.frames"] = len(frames)
    out["obstacles.n_truth"] = n_truth
    out["obstacles.recall"] = n_hit / n_truth if n_truth else None
    out["obstacles.recall_strict"] = n_hit_strict / n_truth if n_truth else None
    out["obstacles.n_truth_newest5"] = n_truth5
    out["obstacles.recall_newest5"] = n_hit5 / n_truth5 if n_truth5 else None
    out["obstacles.recall_newest5_strict"] = n_hit5_strict / n_truth5 if n_truth5 else None
    for key in sorted(by_class_n):
        out[f"obstacles.recall.{key}"] = by_class_hit.get(key, 0) / by_class_n[key]
        out[f"obstacles.n_truth.{key}"] = by_class_n[key]
    out["obstacles.precision"] = tp / (tp + fp) if tp + fp else None
    out["obstacles.precision_strict"] = (tp_strict / (tp_strict + fp_strict)
                                         if tp_strict + fp_strict else None)
    out["obstacles.n_detections"] = int(sum(len(r["detections"]) for r in frames))
    out["obstacles.false_positives"] = fp
    out["obstacles.static_detections"] = n_static
    out["obstacles.velocity_samples"] = len(vel_err)
    out["obstacles.velocity_rmse_mps"] = (float(np.sqrt(np.mean(np.square(vel_err))))
                                          if vel_err else None)
    out["obstacles.velocity_rmse_mps.car"] = (float(np.sqrt(np.mean(np.square(vel_err_car))))
                                              if vel_err_car else None)
    out["obstacles.speed_error_median_mps"] = (float(np.median(speed_err)) if speed_err
                                               else None)
    out.update(_ground_accuracy(run_dir, truth, cfg))
    return out


def _relative_to_enu(truth: Any, v_rel: np.ndarray, T_map_frame: np.ndarray, t_ns: int,
                     kind: str) -> np.ndarray:
    """Vehicle-frame relative velocity -> ENU: rotate, add the true ego velocity."""
    dt = 20_000_000
    try:
        T0, T1 = truth.T_map(np.array([t_ns - dt, t_ns + dt]), frame=kind)
    except ValueError:
        return T_map_frame[:2, :2] @ v_rel
    v_ego = (T1[:2, 3] - T0[:2, 3]) / (2 * dt * 1e-9)
    return T_map_frame[:2, :2] @ v_rel + v_ego
