"""Map and mapped-trajectory metrics against the simulator truth.

- ``map.cloud_to_mesh_rmse_m`` / ``map.cloud_to_mesh_p95_m``: distance of every map point
  (``map.ply`` of the run, else ``map.pcd``) to the true static mesh (``scene.ply``,
  open3d ``RaycastingScene.compute_distance``): absolute accuracy.
- ``map.relative_rmse_m`` (+ ``_p95_m``): the same after one best rigid alignment of the
  whole map to the mesh (robust point-to-plane Gauss-Newton on the closest mesh points):
  internal consistency, what registration can fix; ``map.alignment_m`` / ``_deg`` is that
  transform (the absolute georeferencing bias). All map figures use the points outside
  the truth object boxes (the mesh is the static scene; boxes applied after the
  alignment); ``map.object_fraction`` is the share left out.
- ``map.raw.*``: the same figures for the raw georeferenced clouds of the run
  (``/points/georeferenced``, every ``RAW_STRIDE``-th point), the baseline mapping improves;
  ``map.relative_improvement`` the ratio of the relative figures. ``map.raw_mapped_scans.*``
  (and ``map.relative_improvement_mapped_scans``): the same restricted to the clouds the
  mapper put into its map (``map_scans.json``: not those it waited out while the GNSS/INS
  attitude converged, nor those it never received), when that is a proper subset.
- ``map.completeness``: fraction of the observed true surface (noise-free static hits,
  0.1 m voxels, so "within range and visible") with a map point within 0.1 m;
  ``map.relative_completeness`` the same after the rigid alignment.
- ``mapped.ate_rmse_m``: ``/odometry/mapped`` positions against the true base poses.
- ``lidar_odometry.drift_percent``: over GNSS-free stretches (the truth's outages, or the
  whole drive when the mapper ran GNSS-free throughout), the mean relative translation
  error of sub-segments (KITTI style, lengths in ``DRIFT_LENGTHS_M`` that fit) in percent
  of their length.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["compute", "cloud_to_mesh", "align_to_mesh", "completeness", "drift_percent",
           "mesh_scene", "object_mask", "map_figures", "truth_surface"]

log = logging.getLogger(__name__)

ODOM_TOPIC = "/odometry/mapped"
POINTS_TOPIC = "/points/georeferenced"
MAX_EVAL_POINTS = 400_000
RAW_STRIDE = 20
COVER_TOL_M = 0.1
DRIFT_LENGTHS_M = (50.0, 100.0, 200.0, 400.0, 800.0)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def mesh_scene(mesh):
    """A RaycastingScene holding an open3d (legacy) triangle mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def _subsample(points: np.ndarray, n_max: int) -> np.ndarray:
    if len(points) <= n_max:
        return points
    return points[np.linspace(0, len(points) - 1, n_max).astype(np.int64)]


def cloud_to_mesh(points: np.ndarray, scene) -> np.ndarray:
    """Unsigned distances (m) of (N, 3) points to the mesh of a RaycastingScene."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0)
    return scene.compute_distance(o3d.core.Tensor(
        np.ascontiguousarray(points, np.float32))).numpy().astype(float)


def align_to_mesh(points: np.ndarray, scene, iterations: int = 20,
                  max_dist_m: tuple[float, ...] = (5.0, 3.0, 2.0, 1.0, 0.5, 0.3)
                  ) -> np.ndarray:
    """Best rigid ``T`` (4x4) moving ``points`` onto the mesh (robust point-to-plane GN).

    Coordinates are centred on the points' mean so the rotation is well conditioned.
    """
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    c = points.mean(axis=0)
    P = points - c
    T = np.eye(4)
    for max_d in max_dist_m:
        for _ in range(iterations):
            Q = P @ T[:3, :3].T + T[:3, 3]
            ans = scene.compute_closest_points(o3d.core.Tensor(
                np.ascontiguousarray(Q + c, np.float32)))
            cp = ans["points"].numpy().astype(float) - c
            nrm = ans["primitive_normals"].numpy().astype(float)
            r = ((Q - cp) * nrm).sum(axis=1)
            d = np.linalg.norm(Q - cp, axis=1)
            w = (d < max_d).astype(float)
            w *= 1.0 / np.maximum(1.0, np.abs(r) / 0.05)  # Huber
            J = np.hstack([np.cross(Q, nrm), nrm])
            H = (J * w[:, None]).T @ J
            g = (J * w[:, None]).T @ r
            if w.sum() < 10:
                return T
            x = -np.linalg.lstsq(H, g, rcond=None)[0]
            dT = np.eye(4)
            dT[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
            dT[:3, 3] = x[3:]
            T = dT @ T
            if np.linalg.norm(x) < 1e-6:
                break
    # back to absolute coordinates: p' = R (p - c) + t + c
    out = np.eye(4)
    out[:3, :3] = T[:3, :3]
    out[:3, 3] = T[:3, 3] + c - T[:3, :3] @ c
    return out


def completeness(map_points: np.ndarray, truth_points: np.ndarray,
                 tol_m: float = COVER_TOL_M) -> float:
    """Fraction of (voxel-thinned) truth surface points with a map point within ``tol_m``."""
    from scipy.spatial import cKDTree

    if len(truth_points) == 0:
        return float("nan")
    if len(map_points) == 0:
        return 0.0
    tree = cKDTree(map_points)
    d, _ = tree.query(truth_points, k=1, distance_upper_bound=tol_m)
    return float(np.mean(np.isfinite(d)))


def drift_percent(T_est: np.ndarray, T_true: np.ndarray,
                  lengths_m: tuple[float, ...] = DRIFT_LENGTHS_M,
                  step: int = 5) -> tuple[float, dict[str, float]]:
    """KITTI-style translational drift (%) of one contiguous stretch of poses.

    For every start (every ``step`` poses) and every segment length that fits, the
    relative-pose translation error ``|(T_t0^-1 T_t1)^-1 (T_e0^-1 T_e1)|`` over the
    true path length. Segments shorter than the stretch's length are used; if even the
    shortest does not fit, the whole stretch is one segment. Returns (mean %, per length).
    """
    from lidar_registration.se3 import invert_T

    if len(T_true) < 2:
        return float("nan"), {}
    seg = np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1)
    dist = np.r_[0.0, np.cumsum(seg)]
    total = dist[-1]
    usable = [L for L in lengths_m if L <= total] or [total]
    errs: dict[float, list[float]] = {L: [] for L in usable}
    for i in range(0, len(T_true), step):
        for L in usable:
            j = int(np.searchsorted(dist, dist[i] + L))
            if j >= len(T_true) or dist[j] - dist[i] <= 0:
                continue
            D_true = invert_T(T_true[i]) @ T_true[j]
            D_est = invert_T(T_est[i]) @ T_est[j]
            e = np.linalg.norm((invert_T(D_true) @ D_est)[:3, 3])
            errs[L].append(100.0 * e / (dist[j] - dist[i]))
    per = {f"{L:.0f}m": float(np.mean(v)) for L, v in errs.items() if v}
    allv = [x for v in errs.values() for x in v]
    return (float(np.mean(allv)) if allv else float("nan")), per


def object_mask(points: np.ndarray, truth: Any, margin_m: float = 0.3) -> np.ndarray:
    """True for points inside any truth object box (any scan time) grown by ``margin_m``.

    The truth mesh is the static scene only; parked and moving objects (cars,
    pedestrians) are in the objects' boxes. Map metrics are computed on the points
    outside them (and the excluded fraction is reported), so they measure the map of
    the static scene rather than whether objects were scanned.
    """
    from scipy.spatial import cKDTree

    mask = np.zeros(len(points), bool)
    boxes = {}
    for k in range(truth.n_scans):
        for o in truth.objects(k):
            c = np.asarray(o["center_enu"], float)
            key = (o["id"], *np.round(c / 0.25).astype(int))
            boxes[key] = (c, np.asarray(o["size_lwh"], float), float(o["yaw_rad"]))
    if not boxes or len(points) == 0:
        return mask
    tree = cKDTree(points)
    for c, size, yaw in boxes.values():
        half = size / 2 + margin_m
        idx = np.asarray(tree.query_ball_point(c, float(np.linalg.norm(half))), np.int64)
        if len(idx) == 0:
            continue
        d = points[idx] - c
        cy, sy = np.cos(yaw), np.sin(yaw)
        u = cy * d[:, 0] + sy * d[:, 1]
        v = -sy * d[:, 0] + cy * d[:, 1]
        inside = (np.abs(u) <= half[0]) & (np.abs(v) <= half[1]) & (np.abs(d[:, 2]) <= half[2])
        mask[idx[inside]] = True
    return mask


def _read_map(run_dir: Path) -> np.ndarray | None:
    from lidar_registration.map_io import read_cloud

    for name in ("map.ply", "map.pcd"):
        p = run_dir / name
        if p.exists():
            return read_cloud(p)
    if (run_dir / "map.las").exists():
        from lidar_registration.map_io import read_las

        return read_las(run_dir / "map.las")[0]
    return None


def _frames(run_dir: Path, truth: Any):
    try:
        from lidar_registration.evaluation.georef import _frames as georef_frames

        run_frame, truth_frame = georef_frames(run_dir, truth)
    except Exception as exc:  # noqa: BLE001 - geodesy products optional
        log.debug("no frame information: %s", exc)
        return None
    if run_frame is not None and run_frame != truth_frame:
        return lambda p: run_frame.convert_to(truth_frame, p)
    return None


def _mapped_stamps(run_dir: Path) -> set[int] | None:
    """Stamps of the scans the mapper put into the map (``map_scans.json``), or None."""
    p = run_dir / "map_scans.json"
    if not p.exists():
        return None
    try:
        scans = json.loads(p.read_text())["scans"]
    except (ValueError, KeyError, TypeError) as exc:
        log.warning("unreadable %s: %s", p, exc)
        return None
    return {int(r["stamp_ns"]) for r in scans
            if r.get("mode") != "waiting" and r.get("n_points", 0) > 0}


def map_figures(pts: np.ndarray, scene, truth: Any = None,
                truth_surface: np.ndarray | None = None) -> dict[str, float]:
    """Absolute and relative map figures of (N, 3) points (see the module docstring).

    The whole map is first aligned rigidly to the mesh; the truth object boxes are then
    applied in the aligned frame (so a biased map does not hide its cars from the mask)
    and the same static points are scored before (absolute) and after (relative) the
    alignment. ``truth_surface`` (thinned noise-free hits) adds the completeness, both
    absolute and after the alignment.
    """
    from lidar_registration.se3 import rotation_angle_deg

    out: dict[str, float] = {}
    pts = _subsample(pts[np.isfinite(pts).all(axis=1)], MAX_EVAL_POINTS)
    if len(pts) == 0:
        return out
    T = align_to_mesh(_subsample(pts, 100_000), scene)
    q = pts @ T[:3, :3].T + T[:3, 3]
    keep = np.ones(len(pts), bool)
    if truth is not None:
        keep = ~object_mask(q, truth)
        out["object_fraction"] = float(1.0 - keep.mean())
    d = cloud_to_mesh(pts[keep], scene)
    dr = cloud_to_mesh(q[keep], scene)
    out["cloud_to_mesh_rmse_m"] = _rms(d)
    out["cloud_to_mesh_p95_m"] = float(np.percentile(d, 95))
    out["relative_rmse_m"] = _rms(dr)
    out["relative_p95_m"] = float(np.percentile(dr, 95))
    out["alignment_m"] = float(np.linalg.norm(T[:3, 3]))
    out["alignment_deg"] = rotation_angle_deg(T[:3, :3])
    out["points"] = int(keep.sum())
    if truth_surface is not None and len(truth_surface):
        out["completeness"] = completeness(pts, truth_surface)
        out["relative_completeness"] = completeness(q, truth_surface)
    return out


def truth_surface(truth: Any) -> np.ndarray:
    """The observed static surface: noise-free static hits thinned to 0.1 m voxels."""
    import open3d as o3d

    hits, _ = truth.all_hits_enu(label_filter=(0, 1))
    if len(hits) == 0:
        return hits
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(hits))
    return np.asarray(pc.voxel_down_sample(COVER_TOL_M).points)


def compute(run_dir: str | Path, truth: Any) -> dict[str, Any]:
    """Map, mapped-trajectory and LiDAR-odometry drift metrics of one run."""
    run_dir = Path(run_dir)
    out: dict[str, Any] = {}
    conv = _frames(run_dir, truth)
    mesh, labels = truth.scene_mesh()
    scene = mesh_scene(mesh)
    pts = _read_map(run_dir)
    if pts is not None and len(pts):
        if conv is not None:
            pts = conv(pts)
        fig = map_figures(pts, scene, truth, truth_surface(truth))
        out.update({f"map.{k}": v for k, v in fig.items()})

    mcap = run_dir / "output.mcap"
    if not mcap.exists():
        return out
    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import convert, stamp_to_ns
    from lidar_registration.msgs import pointcloud2 as pc2

    reader = BagReader(mcap)
    mapped = _mapped_stamps(run_dir)
    raw, raw_used = [], []
    for bm in reader.messages(topics=[POINTS_TOPIC]):
        m = bm.message()
        xyz, _ = pc2.read_xyz(m)
        raw.append(xyz[::RAW_STRIDE])
        if mapped is not None and stamp_to_ns(m.header.stamp) in mapped:
            raw_used.append(raw[-1])
    for key, clouds in (("raw", raw), ("raw_mapped_scans", raw_used)):
        if not clouds or (key == "raw_mapped_scans" and len(raw_used) == len(raw)):
            continue
        r = np.concatenate(clouds)
        if conv is not None:
            r = conv(r)
        fig = map_figures(r, scene, truth)
        out.update({f"map.{key}.{k}": v for k, v in fig.items()})
        if "map.relative_rmse_m" in out and out.get(f"map.{key}.relative_rmse_m"):
            suffix = "" if key == "raw" else "_mapped_scans"
            out[f"map.relative_improvement{suffix}"] = (
                out[f"map.{key}.relative_rmse_m"] / max(out["map.relative_rmse_m"], 1e-9))

    stamps, Ts = [], []
    for bm in reader.messages(topics=[ODOM_TOPIC]):
        m = bm.message()
        stamps.append(stamp_to_ns(m.header.stamp))
        Ts.append(convert.pose_to_matrix(m.pose.pose))
    if not stamps:
        return out
    s = np.asarray(stamps, np.int64) + truth.lidar_clock_offset_ns
    T_est = np.stack(Ts)
    ts = truth.poses_stamps_ns
    keep = (s >= ts[0]) & (s <= ts[-1])
    s, T_est = s[keep], T_est[keep]
    if conv is not None and len(s):
        T_est = T_est.copy()
        T_est[:, :3, 3] = conv(T_est[:, :3, 3])
    if not len(s):
        return out
    T_true = truth.T_map(s, "base")
    d = np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=1)
    out["mapped.ate_rmse_m"] = _rms(d)
    out["mapped.samples"] = int(len(s))
    # GNSS-free stretches: truth outages, or the whole drive if the mapper never had GNSS
    free = truth.in_outage(s)
    scans = run_dir / "map_scans.json"
    if scans.exists():
        modes = [r["mode"] for r in json.loads(scans.read_text())["scans"]]
        if modes and all(m in ("init", "lidar_odometry", "prediction", "coarse")
                         for m in modes):
            free[:] = True
    if free.any():
        edges = np.flatnonzero(np.diff(np.r_[0, free.astype(int), 0]))
        vals, dist = [], []
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a < 5:
                continue
            dp, _ = drift_percent(T_est[a:b], T_true[a:b])
            L = float(np.linalg.norm(np.diff(T_true[a:b, :3, 3], axis=0), axis=1).sum())
            if np.isfinite(dp):
                vals.append(dp)
                dist.append(L)
        if vals:
            out["lidar_odometry.drift_percent"] = float(np.average(vals, weights=dist))
            out["lidar_odometry.distance_m"] = float(np.sum(dist))
            out["lidar_odometry.stretches"] = len(vals)
    return out
