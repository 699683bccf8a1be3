"""``lidar-registration align SOURCE TARGET``: register two maps/clouds by conjugate features.

Reads PLY/PCD (open3d) or LAS/LAZ (laspy) or ``.npy`` (N, 3); no initial guess is needed
(FPFH + RANSAC bootstraps the feature correspondences; conjugate planes, lines, corner
points and point groups -- poles as lines along their major eigenvector, compact objects as
centroids -- enter the weighted closed form, which gives the result). Prints
``T_target_source`` (4x4, ``p_target = T p_source``), the scale, q_a and q_r
with the regime; ``--json`` prints one JSON object instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="cloud to move (PLY/PCD/LAS/LAZ/NPY)")
    parser.add_argument("target", help="reference cloud (PLY/PCD/LAS/LAZ/NPY)")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument("--fix-scale", action="store_true",
                        help="rigid transform (scale fixed to 1; use for LiDAR maps)")
    parser.add_argument("--voxel", type=float, default=None,
                        help="coarse (FPFH) voxel size in m (default 1.0)")


def load_points(path: str):
    """(N, 3) float64 points of a PLY/PCD/LAS/LAZ/NPY file; raises ValueError with a reason."""
    import numpy as np

    p = Path(path)
    if not p.exists():
        raise ValueError(f"no such file: {path}")
    ext = p.suffix.lower()
    if ext in (".las", ".laz"):
        import laspy

        las = laspy.read(str(p))
        pts = np.c_[np.asarray(las.x, float), np.asarray(las.y, float), np.asarray(las.z, float)]
    elif ext in (".ply", ".pcd", ".xyz", ".pts"):
        import open3d as o3d

        pts = np.asarray(o3d.io.read_point_cloud(str(p)).points, dtype=np.float64)
    elif ext == ".npy":
        pts = np.load(p).astype(np.float64).reshape(-1, 3)
    else:
        raise ValueError(f"unsupported cloud format {ext!r} (PLY, PCD, LAS, LAZ, NPY)")
    if len(pts) == 0:
        raise ValueError(f"{path}: no points")
    return pts


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import logging

    import numpy as np

    from lidar_registration.features import AlignConfig, align_clouds
    from lidar_registration.similarity import SimilarityError

    log = logging.getLogger("lidar_registration.align")
    try:
        src = load_points(args.source)
        tgt = load_points(args.target)
    except ValueError as err:
        log.error("%s", err)
        print(f"error: {err}", file=sys.stderr)
        return 2
    cfg = AlignConfig(fix_scale=args.fix_scale)
    if args.voxel is not None:
        cfg = dataclasses.replace(cfg, coarse_voxel_m=args.voxel,
                                  coarse_feature_radius_m=5.0 * args.voxel)
    try:
        res = align_clouds(src, tgt, cfg)
    except SimilarityError as err:
        print(f"error: alignment failed: {err.reason}: {err.detail}", file=sys.stderr)
        return 1
    if args.json:
        doc = res.as_dict()
        doc.update(source=str(args.source), target=str(args.target))
        print(json.dumps(doc, indent=2))
        return 0
    with np.printoptions(precision=6, suppress=True):
        print("T_target_source =")
        print(res.T_target_source)
    print(f"scale = {res.scale:.8f}")
    print(f"q_a = {res.q_a:.4f} m   q_r = {res.q_r:.3e} rad   regime: {res.regime}"
          f" ({res.regime_text})")
    print(f"features: {res.n_planes} planes, {res.n_lines} lines, {res.n_points} points"
          f" ({res.n_groups} point groups); coarse ({res.coarse_method}) fitness"
          f" {res.coarse_fitness:.3f}")
    return 0
