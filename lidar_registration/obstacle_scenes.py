"""Small ray-cast scenes with known labels for obstacle tests and benchmarks.

Not the simulator (``lidar_registration.sim``): a few boxes on a parametric road
surface (flat, sloped, with curbs), cast with open3d's ``RaycastingScene`` from a
sensor with a given ring pattern. Every returned point carries the label of the
surface it hit (0 ground, 1 static structure, >= 1000 object), so the ground and
obstacle tests can check against independent truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

__all__ = ["Box", "Scan", "SensorPattern", "Scene", "PATTERNS"]

LABEL_GROUND = 0
LABEL_STATIC = 1
LABEL_OBJECT_BASE = 1000


@dataclass(frozen=True)
class SensorPattern:
    """Ring elevations (deg), columns over a horizontal field of view, mount pose."""

    elevations_deg: tuple[float, ...]
    n_columns: int
    fov_deg: float
    height_m: float
    pitch_deg: float = 0.0
    max_range_m: float = 120.0


PATTERNS = {
    # a forward-looking 4-layer scanner on the bumper, pitched slightly down
    "4layer": SensorPattern((-1.2, -0.4, 0.4, 1.2), 580, 145.0, 0.5, -2.0, 200.0),
    "vlp16": SensorPattern(tuple(np.arange(-15.0, 15.1, 2.0)), 1800, 360.0, 1.8),
    "hdl64": SensorPattern(tuple(np.linspace(-24.9, 2.0, 64)), 2160, 360.0, 1.9),
}


@dataclass(frozen=True)
class Box:
    """An upright box on the road: centre (x, y) on the ground, size (l, w, h), yaw."""

    x: float
    y: float
    length: float
    width: float
    height: float
    yaw: float = 0.0
    label: int = LABEL_OBJECT_BASE
    base_z: float | None = None
    """Ground height under the box (default: the road surface at its centre)."""


@dataclass
class Scan:
    """Points (N, 3) in the sensor frame, per-point labels and ring (layer) index."""

    points: np.ndarray
    labels: np.ndarray
    ring: np.ndarray | None = None


@dataclass
class Scene:
    """Road surface + boxes. ``slope_start_m``/``slope_grade``: a ramp ahead in x, its
    grade reached over ``slope_transition_m`` (a vertical curve);
    ``curb_y_m``: sidewalks at ``|y| > curb_y_m`` raised by ``curb_height_m``; the vertical
    curb face between road and sidewalk is labelled static structure (``LABEL_STATIC``),
    as the simulator labels it, the road and the sidewalk ground."""

    boxes: list[Box] = field(default_factory=list)
    slope_start_m: float | None = None
    slope_grade: float = 0.0
    slope_transition_m: float = 60.0
    curb_y_m: float | None = None
    curb_height_m: float = 0.15
    extent_m: float = 90.0

    def road_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Road surface height at (x, y) (before the sensor mount offset)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = np.zeros(np.broadcast(x, y).shape)
        if self.slope_start_m is not None:
            # a vertical curve: the grade grows linearly over slope_transition_m
            t = np.maximum(x - self.slope_start_m, 0.0)
            L = max(self.slope_transition_m, 1e-6)
            z = z + self.slope_grade * np.where(t < L, t * t / (2 * L), t - L / 2)
        if self.curb_y_m is not None:
            z = z + np.where(np.abs(y) > self.curb_y_m, self.curb_height_m, 0.0)
        return z

    def _ground_mesh(self) -> o3d.t.geometry.TriangleMesh:
        e = self.extent_m
        xs = np.arange(-e, e + 0.01, 1.0)
        if self.slope_start_m is not None:
            xs = np.union1d(xs, [self.slope_start_m])
        ys = np.arange(-e, e + 0.01, 1.0)
        if self.curb_y_m is not None:
            c = self.curb_y_m
            ys = np.union1d(ys, [-c - 1e-3, -c, c, c + 1e-3])
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        gz = self.road_z(gx, gy)
        if self.curb_y_m is not None:  # the vertical curb face between the two columns
            c = self.curb_y_m
            gz = np.where(np.isclose(np.abs(gy), c), 0.0 + self.road_z(gx, 0 * gy), gz)
        verts = np.stack([gx, gy, gz], axis=-1).reshape(-1, 3)
        nx, ny = gx.shape
        i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
        a = (i * ny + j).ravel()
        b = a + ny
        tris = np.concatenate([np.stack([a, b, a + 1], 1), np.stack([a + 1, b, b + 1], 1)])
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(verts.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(tris.astype(np.int32))
        return mesh

    def _box_mesh(self, box: Box) -> o3d.t.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh.create_box(box.length, box.width, box.height)
        v = np.asarray(m.vertices) - [box.length / 2, box.width / 2, 0.0]
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        base = self.road_z(box.x, box.y) if box.base_z is None else box.base_z
        v = v + [box.x, box.y, float(base) - 0.05]
        out = o3d.t.geometry.TriangleMesh()
        out.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
        out.triangle.indices = o3d.core.Tensor(np.asarray(m.triangles).astype(np.int32))
        return out

    def scan(self, pattern: SensorPattern | str, noise_m: float = 0.0,
             seed: int = 0) -> Scan:
        """Cast one sweep; points in the sensor frame (origin ``height_m`` above road 0)."""
        pat = PATTERNS[pattern] if isinstance(pattern, str) else pattern
        rs = o3d.t.geometry.RaycastingScene()
        ids = {rs.add_triangles(self._ground_mesh()): LABEL_GROUND}
        for box in self.boxes:
            ids[rs.add_triangles(self._box_mesh(box))] = box.label
        half = np.radians(pat.fov_deg) / 2.0
        if pat.fov_deg >= 360.0:
            az = np.linspace(-np.pi, np.pi, pat.n_columns, endpoint=False)
        else:
            az = np.linspace(-half, half, pat.n_columns)
        el = np.radians(np.asarray(pat.elevations_deg) + pat.pitch_deg)
        A, E = np.meshgrid(az, el, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
        d = d.reshape(-1, 3)
        origin = np.array([0.0, 0.0, pat.height_m])
        rays = np.hstack([np.tile(origin, (d.shape[0], 1)), d]).astype(np.float32)
        ans = rs.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(float)
        gid = ans["geometry_ids"].numpy()
        hit = np.isfinite(t) & (t <= pat.max_range_m)
        rng = np.random.default_rng(seed)
        t = np.where(hit, t, 0.0)
        t = t + rng.normal(0.0, noise_m, t.shape) if noise_m > 0 else t
        # points in the sensor frame: sensor level (its own pitch removed), origin at mount
        pts_world = origin + d * t[:, None]
        pts = pts_world - origin
        c, s = np.cos(np.radians(pat.pitch_deg)), np.sin(np.radians(pat.pitch_deg))
        # express in the pitched sensor frame: undo the elevation offset ``pitch_deg``
        M = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        pts = pts @ M.T
        lut = np.full(max(ids) + 2, -1, dtype=np.int64)
        for g, lab in ids.items():
            lut[g] = lab
        gid = np.where(hit, gid, max(ids) + 1).astype(np.int64)
        labels = lut[np.clip(gid, 0, lut.size - 1)]
        if self.curb_y_m is not None:
            # returns on the curb face (the ground mesh's vertical strip at |y| = curb_y_m,
            # from the noise-free hit): static structure
            hw = origin + d * np.where(hit, ans["t_hit"].numpy().astype(float), 0.0)[:, None]
            above = hw[:, 2] - self.road_z(hw[:, 0], 0.0 * hw[:, 1])
            face = ((labels == LABEL_GROUND) & (np.abs(np.abs(hw[:, 1]) - self.curb_y_m) < 3e-3)
                    & (above > 2e-3) & (above < self.curb_height_m - 2e-3))
            labels = np.where(face, LABEL_STATIC, labels)
        ring = np.broadcast_to(np.arange(len(el), dtype=np.uint16), A.shape).reshape(-1)
        return Scan(points=pts[hit], labels=labels[hit], ring=ring[hit])
