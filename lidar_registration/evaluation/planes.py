"""Planar-map metrics: ``map.planes.*`` from ``run_dir/planes.json`` vs the true surfaces.

- ``map.planes.count``: surfaces in the map; ``map.planes.true_count``: the scenario's
  ``planes``; ``map.planes.explained_fraction``: as written by the map.
- ``map.planes.matched_count``: estimated surfaces that lie on a true surface (normal within
  ``MATCH_ANGLE_DEG``, centre within ``MATCH_OFFSET_M`` of the true plane and inside its
  rectangle grown by ``MATCH_SLACK_M``); ``map.planes.true_found``: true surfaces with at
  least one such estimate.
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
MATCH_OFFSET_M = 0.3
MATCH_SLACK_M = 1.0


def match_to_truth(planes: list[dict], truth_planes: list[dict]) -> list[tuple[int, int, float,
                                                                               float]]:
    """(estimate index, true index, angle_deg, offset_m) for estimates on a true surface."""
    out = []
    for i, p in enumerate(planes):
        n = np.asarray(p["normal"], float)
        c = np.asarray(p["center"], float)
        best = None
        for j, t in enumerate(truth_planes):
            nt = np.asarray(t["normal"], float)
            nt = nt / np.linalg.norm(nt)
            ang = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(n, nt)), abs(n @ nt))))
            off = float(abs(c @ nt - t["offset"]))
            corners = np.asarray(t["corners_enu"], float)
            ctr = corners.mean(axis=0)
            e1 = corners[1] - corners[0]
            e2 = corners[3] - corners[0]
            a = (c - ctr) @ (e1 / np.linalg.norm(e1))
            b = (c - ctr) @ (e2 / np.linalg.norm(e2))
            inside = (abs(a) <= 0.5 * np.linalg.norm(e1) + MATCH_SLACK_M
                      and abs(b) <= 0.5 * np.linalg.norm(e2) + MATCH_SLACK_M)
            if ang <= MATCH_ANGLE_DEG and off <= MATCH_OFFSET_M and inside:
                if best is None or ang + off < best[2] + best[3]:
                    best = (i, j, ang, off)
        if best is not None:
            out.append(best)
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
    m = match_to_truth(planes, truth_planes)
    angles = np.array([x[2] for x in m])
    offs = np.array([x[3] for x in m])
    out = {
        "map.planes.count": len(planes),
        "map.planes.true_count": len(truth_planes),
        "map.planes.explained_fraction": float(doc.get("explained_fraction", float("nan"))),
        "map.planes.matched_count": len(m),
        "map.planes.true_found": len({x[1] for x in m}),
    }
    if len(m):
        out.update({
            "map.planes.normal_error_deg": float(angles.mean()),
            "map.planes.normal_error_deg.median": float(np.median(angles)),
            "map.planes.normal_error_deg.max": float(angles.max()),
            "map.planes.offset_error_m": float(np.sqrt(np.mean(offs ** 2))),
        })
    else:
        out["map.planes.normal_error_deg"] = float("nan")
    return out
