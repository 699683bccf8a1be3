"""Small synthetic structured scenes and ray-cast scans for mapping tests and benchmarks.

Independent of the simulator (``sim/``): an open3d triangle mesh (ground, box
buildings, poles), and a spinning multi-beam LiDAR model cast against it with
``RaycastingScene`` (VLP-16 / HDL-64 beam tables, range noise). Used to give the
registration and mapping code ground truth before / besides the simulator.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

__all__ = ["LIDAR_MODELS", "street_scene", "corridor_scene", "cast_scan", "mesh_to_scene"]

LIDAR_MODELS = {
    "vlp16": {"elev_deg": np.linspace(-15.0, 15.0, 16), "n_az": 1800, "max_range": 100.0},
    "hdl64": {"elev_deg": np.linspace(-24.8, 2.0, 64), "n_az": 2000, "max_range": 120.0},
}


def _box(centre, size, yaw=0.0) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(-np.asarray(size) / 2)
    R = o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw))
    m.rotate(R, center=(0, 0, 0))
    m.translate(np.asarray(centre, float))
    return m


def street_scene(length_m: float = 400.0, width_m: float = 24.0,
                 seed: int = 0) -> o3d.geometry.TriangleMesh:
    """A straight street (along +x) lined with irregular box buildings and poles."""
    rng = np.random.default_rng(seed)
    parts = []
    ground = _box((length_m / 2, 0, -0.05), (length_m + 200, 400, 0.1))
    parts.append(ground)

    def side(x0, x1, y_sign, offset_y, along_x=True):
        x = x0
        while x < x1:
            w = rng.uniform(6, 18)
            d = rng.uniform(6, 14)
            h = rng.uniform(5, 20)
            setback = rng.uniform(0, 3)
            gap = rng.uniform(0.5, 6)
            c_along = x + w / 2
            c_across = y_sign * (offset_y + setback + d / 2)
            yaw = rng.uniform(-0.08, 0.08)
            if along_x:
                parts.append(_box((c_along, c_across, h / 2), (w, d, h), yaw))
            else:
                parts.append(_box((c_across, c_along, h / 2), (d, w, h), yaw))
            x += w + gap
        for px in np.arange(x0, x1, rng.uniform(15, 25)):
            pos = (px, y_sign * (offset_y - 1.0)) if along_x else (y_sign * (offset_y - 1.0),
                                                                   px)
            parts.append(_box((pos[0], pos[1], 3.0), (0.3, 0.3, 6.0)))

    half = width_m / 2
    side(-20, length_m + 20, +1, half)
    side(-20, length_m + 20, -1, half)
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh


def corridor_scene(length_m: float = 400.0, width_m: float = 8.0) -> o3d.geometry.TriangleMesh:
    """A featureless corridor / tunnel along x: ground, two walls, a ceiling."""
    parts = [_box((length_m / 2, 0, -0.05), (length_m, width_m + 2, 0.1)),
             _box((length_m / 2, width_m / 2 + 0.05, 3), (length_m, 0.1, 6)),
             _box((length_m / 2, -width_m / 2 - 0.05, 3), (length_m, 0.1, 6)),
             _box((length_m / 2, 0, 6.05), (length_m, width_m + 2, 0.1))]
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh


def mesh_to_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene holding ``mesh``."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def cast_scan(scene: o3d.t.geometry.RaycastingScene, T_map_lidar: np.ndarray,
              model: str = "vlp16", range_noise_m: float = 0.01,
              rng: np.random.Generator | None = None, az_step: int = 1) -> np.ndarray:
    """One 360-degree scan in the LiDAR frame, (N, 3); misses are dropped.

    The sensor is held at ``T_map_lidar`` for the whole sweep (a deskewed scan).
    """
    spec = LIDAR_MODELS[model]
    el = np.deg2rad(spec["elev_deg"])
    az = np.linspace(0, 2 * np.pi, spec["n_az"], endpoint=False)[::az_step]
    E, A = np.meshgrid(el, az)
    d_lidar = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)],
                       axis=-1).reshape(-1, 3)
    R, t = T_map_lidar[:3, :3], T_map_lidar[:3, 3]
    d_map = d_lidar @ R.T
    rays = np.hstack([np.broadcast_to(t, d_map.shape), d_map]).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
    ok = np.isfinite(hit) & (hit < spec["max_range"]) & (hit > 1.0)
    r = hit[ok]
    if range_noise_m > 0:
        rng = rng or np.random.default_rng()
        r = r + rng.normal(0, range_noise_m, len(r))
    return d_lidar[ok] * r[:, None]
