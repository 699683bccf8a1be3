"""Planar-map metrics: ``map.planes.*`` from ``run_dir/planes.json`` vs the true surfaces.

The simulator lists every planar surface of its scene (``kind``: facade, end_wall,
back_wall, road, sidewalk, curb, underpass_*, wall, floor, ceiling, ...) with how the drive
observed it, and marks ``counted`` the ones a planar map should contain (rule:
``scenario.json`` ``planes_rule``, see docs/PLANES.md). Metrics:

The surfaces are moved from the run's map frame to the truth ENU frame (the run's
``trajectory.tum`` datum) first.

- ``map.planes.count``: surfaces in the map; ``map.planes.true_count``: counted true
  surfaces (all listed ones for an old truth without kinds);
  ``map.planes.explained_fraction``: as written by the map.
- Matching (so that count agreement is not a coincidence): an estimate matches a true
  surface when the normals agree within ``MATCH_ANGLE_DEG``, the estimate's centre is within
  ``MATCH_OFFSET_M`` of the true plane, and the rectangles overlap: at least
  ``MATCH_OVERLAP`` of the estimate's rectangle (sampled on a grid) lies inside the true
  rectangle grown by ``MATCH_SLACK_M``, or that much of the true rectangle inside the
  estimate. Each estimate's *match* is its best-overlapping true surface.
- ``map.planes.matched_count``: estimates matched to a counted surface;
  ``.matched_uncounted``: matched to a listed surface that is not counted (seen too little);
  ``.unmatched_count``: estimates on no true surface (false surfaces, or clutter);
  ``.true_found``: counted surfaces matched by at least one estimate; ``.true_missed``;
  ``.split_count``: counted surfaces matched by more than one estimate (over-segmentation);
  ``.merged_count``: estimates overlapping more than one counted surface.
- ``map.planes.true_count.<kind>`` / ``.true_found.<kind>``: per kind.
- ``map.planes.normal_error_deg`` (mean), ``.median``, ``.max``: angle between each matched
  estimate and its true surface; ``map.planes.offset_error_m``: RMS distance of the matched
  centres to their true planes.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

LOG = logging.getLogger(__name__)

MATCH_ANGLE_DEG = 5.0
MATCH_OFFSET_M = 0.1
MATCH_SLACK_M = 0.5
MATCH_OVERLAP = 0.25
_GRID = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.5, 0.5, 9)),
                 axis=-1).reshape(-1, 2)


def _rect(corners) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre, unit u, unit v, lengths (2,)) of a rectangle given by 4 ordered corners."""
    c = np.asarray(corners, float)
    e1, e2 = c[1] - c[0], c[3] - c[0]
    lu, lv = np.linalg.norm(e1), np.linalg.norm(e2)
    return c.mean(axis=0), e1 / max(lu, 1e-9), e2 / max(lv, 1e-9), np.array([lu, lv])


def _inside_fraction(a, b, slack: float) -> float:
    """Fraction of rectangle a (grid samples) inside rectangle b grown by ``slack``."""
    ca, ua, va, la = a
    cb, ub, vb, lb = b
    pts = ca + (_GRID[:, :1] * la[0]) * ua + (_GRID[:, 1:] * la[1]) * va
    rel = pts - cb
    inside = (np.abs(rel @ ub) <= 0.5 * lb[0] + slack) & (np.abs(rel @ vb) <= 0.5 * lb[1] + slack)
    return float(inside.mean())


def overlaps(planes: list[dict], truth_planes: list[dict]) -> np.ndarray:
    """(estimates, truths) overlap scores; 0 where the normal / offset gates fail."""
    out = np.zeros((len(planes), len(truth_planes)))
    truth = []
    for t in truth_planes:
        nt = np.asarray(t["normal"], float)
        truth.append((nt / np.linalg.norm(nt), float(t["offset"]), _rect(t["corners_enu"])))
    for i, p in enumerate(planes):
        n = np.asarray(p["normal"], float)
        c = np.asarray(p["center"], float)
        rp = _rect(p["corners"]) if "corners" in p else (c, np.zeros(3), np.zeros(3),
                                                         np.zeros(2))
        for j, (nt, off_t, rt) in enumerate(truth):
            ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(n, nt)), abs(n @ nt)))
            if ang > MATCH_ANGLE_DEG or abs(c @ nt - off_t) > MATCH_OFFSET_M:
                continue
            out[i, j] = max(_inside_fraction(rp, rt, MATCH_SLACK_M),
                            _inside_fraction(rt, rp, MATCH_SLACK_M))
    return out


def match_to_truth(planes: list[dict], truth_planes: list[dict]) -> list[tuple[int, int, float,
                                                                               float]]:
    """(estimate index, true index, angle_deg, offset_m): each estimate's best-overlapping
    true surface (only estimates that match one)."""
    ov = overlaps(planes, truth_planes)
    out = []
    for i in np.flatnonzero(ov.max(axis=1, initial=0.0) >= MATCH_OVERLAP):
        j = int(np.argmax(ov[i]))
        n = np.asarray(planes[i]["normal"], float)
        nt = np.asarray(truth_planes[j]["normal"], float)
        nt /= np.linalg.norm(nt)
        ang = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(n, nt)), abs(n @ nt))))
        off = float(abs(np.asarray(planes[i]["center"], float) @ nt
                        - truth_planes[j]["offset"]))
        out.append((int(i), j, ang, off))
    return out


def compute(run_dir, truth) -> dict:
    """Metrics ``map.planes.*``; empty when the run wrote no planes.json."""
    path = Path(run_dir) / "planes.json"
    if not path.exists():
        LOG.info("no %s: planar-map metrics skipped", path)
        return {}
    doc = json.loads(path.read_text())
    planes = doc.get("planes", [])
    truth_planes = list(getattr(truth, "planes", None) or [])
    conv = _run_to_truth(run_dir, truth)
    if conv is not None:
        planes = [_converted(p, conv) for p in planes]
    return score(planes, truth_planes, doc.get("explained_fraction", float("nan")))


def _run_to_truth(run_dir, truth):
    """Point conversion from the run's map frame to the truth ENU frame (None: the same)."""
    try:
        from lidar_registration.evaluation.mapping import _frames
    except ImportError:  # pragma: no cover
        return None
    return _frames(Path(run_dir), truth)


def _converted(p: dict, conv) -> dict:
    """A planes.json surface moved into the truth frame (centre, corners, normal)."""
    c = np.asarray(p["center"], float)
    n = np.asarray(p["normal"], float)
    pts = conv(np.vstack([c, c + n, np.asarray(p["corners"], float)]))
    n2 = pts[1] - pts[0]
    n2 /= np.linalg.norm(n2)
    return {**p, "center": pts[0].tolist(), "normal": n2.tolist(),
            "offset": float(n2 @ pts[0]), "corners": pts[2:].tolist()}


def score(planes: list[dict], truth_planes: list[dict], explained=float("nan")) -> dict:
    """The ``map.planes.*`` metrics of estimated surfaces (planes.json form) vs the truth."""
    has_kinds = bool(truth_planes) and all("counted" in t for t in truth_planes)
    if truth_planes and not has_kinds:
        LOG.warning("planes truth has no kinds / observation (old simulator output): every "
                    "listed surface counts")
    counted = np.array([bool(t.get("counted", True)) for t in truth_planes], bool)
    ov = overlaps(planes, truth_planes)
    hit = ov >= MATCH_OVERLAP
    m = match_to_truth(planes, truth_planes)
    best = {i: j for i, j, _, _ in m}
    matched = [x for x in m if counted[x[1]]]
    n_true = int(counted.sum())
    found = hit[:, counted].any(axis=0) if len(planes) else np.zeros(n_true, bool)
    per_true = np.bincount([j for _, j in best.items()], minlength=len(truth_planes))
    out = {
        "map.planes.count": len(planes),
        "map.planes.true_count": n_true,
        "map.planes.truth_has_kinds": int(has_kinds),
        "map.planes.explained_fraction": float(explained),
        "map.planes.matched_count": len(matched),
        "map.planes.matched_uncounted": len(m) - len(matched),
        "map.planes.unmatched_count": len(planes) - len(m),
        "map.planes.true_found": int(found.sum()),
        "map.planes.true_missed": int(n_true - found.sum()),
        "map.planes.split_count": int(np.count_nonzero(per_true[counted] > 1)),
        "map.planes.merged_count": int(np.count_nonzero(hit[:, counted].sum(axis=1) > 1))
        if len(planes) else 0,
    }
    if has_kinds:
        kinds = np.array([t.get("kind", "surface") for t in truth_planes])
        for k in sorted(set(kinds[counted])):
            sel = (kinds == k)[counted]
            out[f"map.planes.true_count.{k}"] = int(sel.sum())
            out[f"map.planes.true_found.{k}"] = int(found[sel].sum())
    angles = np.array([x[2] for x in matched])
    offs = np.array([x[3] for x in matched])
    if len(matched):
        out.update({
            "map.planes.normal_error_deg": float(angles.mean()),
            "map.planes.normal_error_deg.median": float(np.median(angles)),
            "map.planes.normal_error_deg.max": float(angles.max()),
            "map.planes.offset_error_m": float(np.sqrt(np.mean(offs ** 2))),
        })
    else:
        out["map.planes.normal_error_deg"] = float("nan")
    return out
