"""LiDAR models: firing pattern, per-point timing, ray casting against the world, noise.

Rays are cast from the sensor pose at each point's own (true) time, so the published scan
is skewed by the vehicle motion exactly as a spinning sensor's would be. Moving objects are
frozen at the sweep's mid-time within one sweep (their truth boxes are given at that time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

VLP16_ELEVATIONS_FIRING = [-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15]


@dataclass(frozen=True)
class LidarModel:
    """A LiDAR's geometry and error model."""

    name: str
    rate_hz: float
    elevations_deg: np.ndarray     # per laser, in firing order
    n_columns: int
    azimuth_start_rad: float       # azimuth of column 0 (LiDAR frame, x forward, CCW positive)
    azimuth_span_rad: float        # swept clockwise (azimuth decreases with time)
    scan_fraction: float           # fraction of the period the columns occupy
    laser_dt_s: float              # firing offset between consecutive lasers of a column
    max_range_m: float
    min_range_m: float
    range_sigma_m: float
    dropout: float                 # random no-return probability

    @property
    def period_s(self) -> float:
        """Sweep period."""
        return 1.0 / self.rate_hz

    @property
    def n_lasers(self) -> int:
        """Lasers (rings / layers)."""
        return len(self.elevations_deg)

    def rings(self) -> np.ndarray:
        """Ring index per laser (0 = lowest elevation), firing order."""
        return np.argsort(np.argsort(self.elevations_deg)).astype(np.uint16)

    def pattern(self):
        """One sweep in firing order: (dirs_lidar (M, 3), rel_time_ns (M,) int64, ring (M,),
        column (M,)). Azimuth follows the point's own time (continuous rotation)."""
        n_l, n_c = self.n_lasers, self.n_columns
        col_dt = self.period_s * self.scan_fraction / n_c
        col = np.repeat(np.arange(n_c), n_l)
        laser = np.tile(np.arange(n_l), n_c)
        rel_s = col * col_dt + laser * self.laser_dt_s
        rel_ns = np.round(rel_s * 1e9).astype(np.int64)
        frac = rel_ns * 1e-9 / (self.period_s * self.scan_fraction)
        az = self.azimuth_start_rad - self.azimuth_span_rad * frac
        el = np.radians(np.asarray(self.elevations_deg, float))[laser]
        dirs = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return dirs, rel_ns, self.rings()[laser], col.astype(np.uint16)


def make_lidar(name: str, rate_hz: float | None = None,
               horizontal_resolution_deg: float | None = None) -> LidarModel:
    """The models: ``vlp16``, ``hdl64`` (2160 x 64 at 10 Hz), ``4layer`` (145 deg / 580)."""
    if name == "vlp16":
        rate = rate_hz or 10.0
        res = horizontal_resolution_deg or 0.2 * rate / 10.0
        return LidarModel("vlp16", rate, np.array(VLP16_ELEVATIONS_FIRING, float),
                          int(round(360.0 / res)), np.pi, 2 * np.pi, 1.0, 2.304e-6, 100.0, 0.8,
                          0.015, 0.01)
    if name == "hdl64":
        rate = rate_hz or 10.0
        res = horizontal_resolution_deg or 360.0 / 2160 * rate / 10.0
        upper = np.linspace(2.0, -8.33, 32)
        lower = np.linspace(-8.83, -24.33, 32)
        el = np.empty(64)
        el[0::2], el[1::2] = upper, lower                 # upper/lower blocks fire in pairs
        return LidarModel("hdl64", rate, el, int(round(360.0 / res)), np.pi, 2 * np.pi, 1.0,
                          0.0, 120.0, 0.9, 0.02, 0.01)
    if name == "4layer":
        rate = rate_hz or 12.5
        return LidarModel("4layer", rate, np.array([-1.2, -0.4, 0.4, 1.2]), 580,
                          np.radians(72.5), np.radians(145.0), 1.0, 0.0, 200.0, 0.3, 0.04,
                          0.005)
    raise ValueError(f"unknown LiDAR model {name!r}")


class Raycaster:
    """The static scene (built once) plus a per-sweep scene of moving objects."""

    def __init__(self, vertices, triangles, threads=1):
        self.threads = int(threads)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                 o3d.core.Tensor(triangles.astype(np.uint32)))

    def _cast(self, scene, origins, dirs):
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.threads)
        return (ans["t_hit"].numpy().astype(np.float64), ans["geometry_ids"].numpy(),
                ans["primitive_ids"].numpy(), ans["primitive_normals"].numpy())

    def cast(self, origins, dirs, dynamic_meshes=()):
        """Nearest hit of unit rays: (range (inf = none), kind (0 static, k+1 dynamic mesh k,
        -1 none), primitive id, normal (M, 3))."""
        r, gid, prim, nrm = self._cast(self.scene, origins, dirs)
        kind = np.where(np.isfinite(r), 0, -1)
        if dynamic_meshes:
            dyn = o3d.t.geometry.RaycastingScene()
            for v, f in dynamic_meshes:
                dyn.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                  o3d.core.Tensor(f.astype(np.uint32)))
            r2, gid2, prim2, nrm2 = self._cast(dyn, origins, dirs)
            closer = r2 < r
            r = np.where(closer, r2, r)
            kind = np.where(closer, gid2.astype(np.int64) + 1, kind)
            prim = np.where(closer, prim2, prim)
            nrm = np.where(closer[:, None], nrm2, nrm)
        return r, kind, prim, nrm

    def hits_anything(self, origins, dirs, mask_triangles):
        """True where the ray's first static hit is a triangle flagged in mask_triangles."""
        r, _, prim, _ = self._cast(self.scene, origins, dirs)
        hit = np.isfinite(r)
        out = np.zeros(len(r), bool)
        out[hit] = mask_triangles[prim[hit]]
        return out
