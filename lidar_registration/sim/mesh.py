"""Triangle-mesh building blocks: ribbons along a centerline, walls, boxes, cylinders.

Every triangle carries a truth label (0 ground, 1 static structure, 1000 + id objects), a
reflectivity in [0, 1] (drives the intensity) and a sky-blocking flag (GNSS outage).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

LABEL_GROUND = 0
LABEL_STATIC = 1
LABEL_OBJECT_BASE = 1000


class MeshBuilder:
    """Accumulates triangles with per-triangle attributes."""

    def __init__(self):
        self._v, self._f, self._label, self._refl, self._sky = [], [], [], [], []
        self._nv = 0

    def add(self, vertices, triangles, label, reflectivity, sky_blocking=False) -> np.ndarray:
        """Add triangles; returns their triangle indices in the final mesh."""
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        first = sum(len(f) for f in self._f)
        self._v.append(vertices)
        self._f.append(triangles + self._nv)
        self._nv += len(vertices)
        n = len(triangles)
        self._label.append(np.full(n, label, dtype=np.int32))
        self._refl.append(np.broadcast_to(np.asarray(reflectivity, np.float32), (n,)).copy())
        self._sky.append(np.full(n, bool(sky_blocking)))
        return np.arange(first, first + n)

    def build(self):
        """(vertices (V, 3), triangles (F, 3), labels (F,), reflectivity (F,), sky (F,))."""
        if not self._v:
            return (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int32),
                    np.zeros(0, np.float32), np.zeros(0, bool))
        return (np.concatenate(self._v), np.concatenate(self._f),
                np.concatenate(self._label), np.concatenate(self._refl),
                np.concatenate(self._sky))


def grid_triangles(n_rows: int, n_cols: int) -> np.ndarray:
    """Triangles of a (n_rows x n_cols) vertex grid stored row-major."""
    r, c = np.meshgrid(np.arange(n_rows - 1), np.arange(n_cols - 1), indexing="ij")
    a = (r * n_cols + c).ravel()
    b, d = a + 1, a + n_cols
    e = d + 1
    return np.concatenate([np.column_stack([a, b, e]), np.column_stack([a, e, d])])


def ribbon(centerline, terrain, s0, s1, laterals, dz, step=1.0):
    """Surface between lateral offsets along [s0, s1]; z = terrain + dz (scalar or per
    lateral). Returns (vertices, triangles)."""
    s = np.arange(s0, s1 + 1e-9, step)
    if s[-1] < s1 - 1e-6:
        s = np.append(s, s1)
    laterals = np.asarray(laterals, dtype=float)
    dz = np.broadcast_to(np.asarray(dz, dtype=float), laterals.shape)
    pts = []
    for lat, z in zip(laterals, dz):
        xy = centerline.offset(s, lat)
        pts.append(np.column_stack([xy, terrain.height(xy[:, 0], xy[:, 1]) + z]))
    v = np.stack(pts, axis=1).reshape(-1, 3)        # row = station, col = lateral
    return v, grid_triangles(len(s), len(laterals))


def wall(centerline, terrain, s0, s1, lateral, z_bottom, z_top, step=1.0, base_lateral=None):
    """Vertical wall at a lateral offset from terrain+z_bottom to terrain+z_top (terrain
    sampled at ``base_lateral`` if given, so a building's top is level across its depth)."""
    s = np.arange(s0, s1 + 1e-9, step)
    if s[-1] < s1 - 1e-6:
        s = np.append(s, s1)
    xy = centerline.offset(s, lateral)
    bxy = xy if base_lateral is None else centerline.offset(s, base_lateral)
    h = terrain.height(bxy[:, 0], bxy[:, 1])
    v = np.stack([np.column_stack([xy, h + z_bottom]), np.column_stack([xy, h + z_top])],
                 axis=1).reshape(-1, 3)
    return v, grid_triangles(len(s), 2)


def quad(corners):
    """Planar quad from 4 corners in order. Returns (vertices, triangles)."""
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]])


def box(size_lwh, center, yaw, z_bottom=None):
    """Oriented box (length along heading). ``center`` is the box centre unless z_bottom."""
    m = o3d.geometry.TriangleMesh.create_box(*size_lwh)
    v = np.asarray(m.vertices) - np.asarray(size_lwh) / 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    center = np.asarray(center, float).copy()
    if z_bottom is not None:
        center[2] = z_bottom + size_lwh[2] / 2.0
    return v @ R.T + center, np.asarray(m.triangles)


def cylinder(radius, height, base, resolution=10):
    """Vertical cylinder standing on ``base``."""
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=resolution, split=1)
    v = np.asarray(m.vertices) + np.asarray(base, float) + [0.0, 0.0, height / 2.0]
    return v, np.asarray(m.triangles)


def car_template(length=4.5, width=1.8, height=1.5):
    """A car in its own frame (x forward, origin at the bottom centre): body + cabin."""
    vb, fb = box((length, width, 0.55 * height), (0, 0, 0), 0.0, z_bottom=0.25 * height)
    vc, fc = box((0.55 * length, 0.92 * width, 0.35 * height), (-0.05 * length, 0, 0), 0.0,
                 z_bottom=0.8 * height)
    vw, fw = box((0.8 * length, 0.9 * width, 0.25 * height), (0, 0, 0), 0.0, z_bottom=0.0)
    return (np.concatenate([vb, vc, vw]),
            np.concatenate([fb, fc + len(vb), fw + len(vb) + len(vc)]))


def box_template(length, width, height):
    """A box in its own frame, origin at the bottom centre."""
    return box((length, width, height), (0, 0, 0), 0.0, z_bottom=0.0)


def place(template, position_bottom, yaw):
    """Template vertices moved to a bottom-centre position and heading."""
    v, f = template
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return v @ R.T + np.asarray(position_bottom, float), f
