"""Keyframe point sets in the map frame from simulator truth (hit points + range noise).

Shared by bench/bench_planes.py and the slow simulation tests: it stands in for the
map-building node (which feeds OnlinePlanarMap from georeferenced clouds) when only the
algorithm is under test.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
from scipy.spatial.transform import Rotation


def load_tum(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray, Rotation]:
    """TUM file -> (t_s, positions (N, 3), rotations)."""
    a = np.loadtxt(path, comments="#")
    return a[:, 0], a[:, 1:4], Rotation.from_quat(a[:, 4:8])


def keyframes(sim_dir, every_m: float = 1.0, sigma_m: float | None = None, seed: int = 0,
              max_scans: int | None = None, stride: int = 1):
    """Yield (points_map (N, 3), origin_map (3,)) per keyframe scan of a simulated drive.

    Points are the true hit points with Gaussian range noise (the sensor's range sigma
    unless ``sigma_m``) along the ray from the LiDAR origin at each point's time.
    A scan becomes a keyframe when the LiDAR moved ``every_m`` since the last one.
    """
    truth = pathlib.Path(sim_dir) / "truth"
    scen = json.loads((truth / "scenario.json").read_text())
    sigma = scen["lidar"]["range_sigma_m"] if sigma_m is None else sigma_m
    with np.load(truth / "points_truth.npz") as npz:
        if "hit_enu" not in npz.files:
            raise ValueError(f"{sim_dir}: simulate with --full-truth (hit_enu needed)")
        z = {k: npz[k] for k in ("offsets", "point_stamps_ns", "hit_enu")}
    t, pos, _ = load_tum(truth / "poses_lidar.tum")
    off = z["offsets"]
    rng = np.random.default_rng(seed)
    last = None
    n = len(off) - 1 if max_scans is None else min(len(off) - 1, max_scans)
    for s in range(0, n, stride):
        a, b = off[s], off[s + 1]
        if b <= a:
            continue
        ts = z["point_stamps_ns"][a:b] * 1e-9
        ts = np.clip(ts, t[0], t[-1])
        origin_pts = np.c_[[np.interp(ts, t, pos[:, k]) for k in range(3)]].T
        origin = origin_pts.mean(axis=0)
        if last is not None and np.linalg.norm(origin - last) < every_m:
            continue
        last = origin
        hit = z["hit_enu"][a:b]
        ray = hit - origin_pts
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
        pts = hit + rng.normal(scale=sigma, size=(len(hit), 1)) * ray
        yield pts, origin
