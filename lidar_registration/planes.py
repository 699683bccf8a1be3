"""Compact planar maps by online EM (Thrun et al., ICRA 2000; METHODS.md section 5).

The world is a set of rectangular flat surfaces (unit normal, offset, in-plane orientation
and extent) plus a uniform "non-flat" class. Poses are given: :meth:`OnlinePlanarMap.update`
takes points already in the map frame.

Measurement model: the distance of point z to surface j is its distance to the rectangle,
``d^2 = (n.z - beta)^2 + du^2 + dv^2`` (du, dv: how far the in-plane projection lies
outside the rectangle grown by ``extent_margin_m``; 0 inside), Gaussian with sigma; a
non-flat point is uniform over ``[0, z_max]``. E-step: soft correspondences
``e_ij ~ exp(-d^2 / 2 sigma^2)``, ``e_i* ~ sqrt(2 pi) sigma / z_max``, normalised over the
surfaces and the non-flat class. M-step: weighted plane fit with the unit-normal constraint
(the Lagrangian solution is the eigenvector of the smallest eigenvalue of the weighted
scatter), the in-plane axes are the other eigenvectors, the extents come from the points
whose most likely surface is j.

Online: every step works on a bounded *active set*: the new (voxel-downsampled) points
plus old points that are still unsettled (boundary points between surfaces, unexplained
points). Each active point has a counter of consecutive E-steps with the same most likely
surface; when it reaches ``freeze_after`` (and the point is not a boundary point) the point
is retired: its responsibilities are folded into the frozen sufficient statistics
(sum w, sum w z, sum w z z^T) of the surfaces and it leaves the active set. Only surfaces
whose most-likely correspondences changed are re-estimated. Model selection: unexplained
points seed new surfaces (RANSAC + 2-D connectivity), near-coplanar neighbouring surfaces
are merged, surfaces with too little support are removed.

Coordinates are kept relative to an internal origin (the first update's sensor origin), so
UTM-sized map coordinates lose no precision in the scatter sums.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
from scipy import ndimage

from lidar_registration.arrays import BLAS_SERIAL_MNK as _BLAS_SERIAL_MNK
from lidar_registration.arrays import finite_rows

LOG = logging.getLogger(__name__)

__all__ = ["OnlinePlanarMap", "Plane", "PlanarMapConfig", "planes_to_markers"]

SCHEMA = "lidar_registration/planes/1"
_S = np.sqrt(0.5)
_HULL_DIRS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [_S, _S], [-_S, -_S], [_S, -_S],
                       [-_S, _S]])


def rectangle_corners(center: np.ndarray, axis_u: np.ndarray, axis_v: np.ndarray,
                      extent: np.ndarray) -> np.ndarray:
    """(4, 3) corners of the rectangle ``center +- extent/2`` along ``axis_u``, ``axis_v``
    (counter-clockwise about ``axis_u x axis_v``)."""
    hu = 0.5 * extent[0] * np.asarray(axis_u)
    hv = 0.5 * extent[1] * np.asarray(axis_v)
    c = np.asarray(center)
    return np.array([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv])


@dataclasses.dataclass(frozen=True)
class PlanarMapConfig:
    """Online EM planar-map parameters (the ``planes`` section of map_building)."""

    enabled: bool = True
    sigma_m: float = 0.03            # measurement noise of the point-to-plane distance
    z_max_m: float = 100.0           # range of the uniform non-flat class
    voxel_m: float = 0.4             # downsampling of each update's points
    em_iterations: int = 1           # E/M iterations per update
    extent_margin_m: float = 0.3     # in-plane growth allowed per step outside a rectangle
    freeze_after: int = 2            # stable E-steps (incl. its first) before a point retires
    settled_probability: float = 0.9  # below: boundary point (not frozen by the counter)
    max_point_age: int = 4           # steps an unexplained / boundary point stays active
    max_active_points: int = 30000   # hard bound of the active set (oldest retired first)
    seed_min_points: int = 40        # minimal support of a new surface
    seed_min_width_m: float = 0.5    # smallest in-plane spread (second axis, std) of a seed
    seed_cell_m: float = 0.6         # 2-D connectivity cell of the seed component ...
    seed_cell_per_m: float = 0.04    # ... grown with the range (scan-line spacing)
    seed_max_rms_factor: float = 0.7  # a seed's rms distance to its plane <= this * sigma
    seed_ransac_iterations: int = 200  # 100: seeds on poorer hypotheses, wider count spread
    seed_min_incidence: float = 0.015  # median |cos| of the ray-normal angle of a seed's
    #                                    points (grazing below ~0.9 deg: scan-line artefacts)
    seed_radius_m: float = 10.0      # seeds are fitted in a neighbourhood of this radius
    seed_min_radius_m: float = 2.5   # ... halved while too thick, down to this (curved
    #                                    façades / ground: 10, 5, 2.5 m tiles)
    seed_max_per_step: int = 8
    max_rms_factor: float = 1.25     # surfaces thicker than this * sigma are removed
    close_rms_factor: float = 0.8    # thicker than this * sigma: the surface stops growing
    min_support_points: int = 40     # surfaces below this support are removed ...
    remove_after_steps: int = 3      # ... once they are this many steps old
    merge_angle_deg: float = 6.0
    merge_offset_m: float = 0.15
    merge_gap_m: float = 2.0
    merge_max_rms_factor: float = 1.0  # merge only if the joint fit stays this flat (* sigma)
    merge_max_var_ratio: float = 2.0  # ... and its variance <= this * the parts' pooled one
    seed: int = 0                    # RNG seed of the RANSAC (deterministic runs)
    keyframe_distance_m: float = 0.0  # update only when the sensor moved this far since the
    #                                    last applied update (0: every update is applied) ...
    keyframe_max_skip: int = 0       # ... or after this many skipped calls, if it moved a
    #                                    quarter of that (slow platforms; 0: off)

    def __post_init__(self) -> None:
        positive = ("sigma_m", "z_max_m", "voxel_m", "seed_cell_m", "merge_offset_m",
                    "seed_radius_m", "seed_min_radius_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"planes.{name} must be > 0, got {getattr(self, name)}")
        if self.keyframe_max_skip < 0:
            raise ValueError("planes.keyframe_max_skip must be >= 0")
        for name in ("em_iterations", "freeze_after", "max_point_age", "seed_min_points",
                     "seed_ransac_iterations", "max_active_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"planes.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.5 <= self.settled_probability < 1.0:
            raise ValueError("planes.settled_probability must be in [0.5, 1)")
        if self.z_max_m ** 2 <= 2 * np.pi * self.sigma_m ** 2:
            raise ValueError("planes.z_max_m must exceed sqrt(2 pi) sigma_m")
        for name in ("extent_margin_m", "merge_gap_m", "seed_min_width_m", "merge_angle_deg",
                     "keyframe_distance_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"planes.{name} must be >= 0")


@dataclasses.dataclass(frozen=True)
class Plane:
    """A rectangular planar surface in the map frame.

    ``normal . x = offset``; the rectangle is ``center + a axis_u + b axis_v`` with
    ``|a| <= extent[0] / 2``, ``|b| <= extent[1] / 2``; ``axis_u x axis_v = normal``.
    """

    id: int
    normal: np.ndarray
    offset: float
    center: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    extent: np.ndarray
    support: int
    rms_m: float

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) rectangle corners (counter-clockwise about the normal)."""
        return rectangle_corners(self.center, self.axis_u, self.axis_v, self.extent)

    def as_dict(self) -> dict:
        """The JSON form (see docs/PLANES.md)."""
        return {
            "id": int(self.id),
            "normal": [float(x) for x in self.normal],
            "offset": float(self.offset),
            "center": [float(x) for x in self.center],
            "axis_u": [float(x) for x in self.axis_u],
            "axis_v": [float(x) for x in self.axis_v],
            "extent_m": [float(x) for x in self.extent],
            "corners": [[float(x) for x in c] for c in self.corners],
            "support": int(self.support),
            "rms_m": float(self.rms_m),
        }


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point (the centroid) per occupied voxel."""
    if len(points) == 0:
        return points
    k0, k1, k2 = (np.floor(points[:, k] / voxel_m).astype(np.int64) for k in range(3))
    k0, k1, k2 = k0 - k0.min(), k1 - k1.min(), k2 - k2.min()
    flat = (k0 * (k1.max() + 1) + k1) * (k2.max() + 1) + k2
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts))
                     for k in range(3)], axis=1)
    return sums / counts[:, None]


def _fit_scatter(W, S1, S2):
    """Batched weighted plane fit: mean, eigenvalues (ascending), eigenvectors (columns)."""
    mu = S1 / W[:, None]
    C = S2 / W[:, None, None] - mu[:, :, None] * mu[:, None, :]
    C = 0.5 * (C + np.transpose(C, (0, 2, 1)))
    vals, vecs = np.linalg.eigh(C)
    return mu, np.maximum(vals, 0.0), vecs


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _pair_sums(ii: np.ndarray, kk: np.ndarray, r: np.ndarray, P: np.ndarray, K: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-surface (W (K,), S1 (K, 3), S2 (K, 3, 3)) of the sparse responsibilities given as
    pairs (point ii, surface kk, responsibility r): sum r, sum r p, sum r p p^T (bincounts,
    O(pairs))."""
    p = np.take(P, ii, axis=0)
    rp = p * r[:, None]
    W = np.bincount(kk, weights=r, minlength=K)
    S1 = np.stack([np.bincount(kk, weights=rp[:, a], minlength=K) for a in range(3)], axis=1)
    S2 = np.empty((K, 3, 3))
    for a, b in _UPPER:
        S2[:, a, b] = S2[:, b, a] = np.bincount(kk, weights=rp[:, a] * p[:, b], minlength=K)
    return W, S1, S2


@dataclasses.dataclass
class PlanarBatch:
    """A prepared update of the planar map (:meth:`OnlinePlanarMap.prepare`)."""

    points_local: np.ndarray   # (N, 3) the new (finite) points, minus map_origin
    viewpoint: np.ndarray      # sensor origin minus map_origin
    map_origin: np.ndarray     # the planar map's origin (the first keyframe's sensor origin)
    subsampled: bool = True    # points_local already voxel-subsampled (else apply() does)
    prepare_s: float = 0.0


class OnlinePlanarMap:
    """Online EM map of rectangular planar surfaces (see the module docstring)."""

    def __init__(self, config: PlanarMapConfig | None = None) -> None:
        self.config = config or PlanarMapConfig()
        c = self.config
        self._rng = np.random.default_rng(c.seed)
        self._log_star = np.log(np.sqrt(2 * np.pi) * c.sigma_m / c.z_max_m)
        self._origin: np.ndarray | None = None
        self._last_key: np.ndarray | None = None   # sensor origin of the last applied update
        self._skipped = 0                            # calls skipped since then
        self._step = 0
        self._next_id = 0
        self._seen = 0
        self._retired_nonflat = 0
        # surfaces (index-aligned arrays)
        self._ids = np.zeros(0, np.int64)
        self._n = np.zeros((0, 3))
        self._u = np.zeros((0, 3))
        self._v = np.zeros((0, 3))
        self._mu = np.zeros((0, 3))       # weighted centroid (on the plane)
        self._center = np.zeros((0, 3))   # rectangle centre
        self._half = np.zeros((0, 2))     # half extents along u, v
        self._rms = np.zeros(0)
        self._fW = np.zeros(0)            # frozen statistics
        self._fS1 = np.zeros((0, 3))
        self._fS2 = np.zeros((0, 3, 3))
        self._tW = np.zeros(0)            # totals of the last M-step
        self._tS1 = np.zeros((0, 3))
        self._tS2 = np.zeros((0, 3, 3))
        self._hull = np.zeros((0, 8, 3))   # extreme support points
        self._fcount = np.zeros(0, np.int64)
        self._closed = np.zeros(0, bool)    # stopped growing (thick: curved beyond it)
        self._born = np.zeros(0, np.int64)
        # active points
        self._P = np.zeros((0, 3))
        self._ml_id = np.zeros(0, np.int64)   # most likely surface id, -1 non-flat
        self._count = np.zeros(0, np.int64)
        self._age = np.zeros(0, np.int64)
        self._bounds = (np.zeros(3), np.zeros(3))   # of the active set (set per update)
        self.last_timing: dict = {}
        self.merged_into: dict[int, int] = {}   # id of a merged surface -> id it joined

    # ------------------------------------------------------------------ public API
    @property
    def planes(self) -> list[Plane]:
        """The current surfaces (map frame), ordered by id."""
        if self._origin is None:
            return []
        support = self._support()
        out = []
        for k in np.argsort(self._ids):
            center = self._center[k] + self._origin
            n = self._n[k]
            out.append(Plane(
                id=int(self._ids[k]), normal=n.copy(), offset=float(n @ center),
                center=center, axis_u=self._u[k].copy(), axis_v=self._v[k].copy(),
                extent=2.0 * self._half[k], support=int(support[k]), rms_m=float(self._rms[k]),
            ))
        return out

    def resolve_id(self, plane_id: int) -> int:
        """The current id of a surface (follows merges); the id itself if never merged."""
        while plane_id in self.merged_into:
            plane_id = self.merged_into[plane_id]
        return plane_id

    @property
    def explained_fraction(self) -> float:
        """Fraction of the (downsampled) points seen whose most likely class is a surface."""
        if self._seen == 0:
            return 0.0
        return float(self._support().sum()) / self._seen

    @property
    def points_seen(self) -> int:
        """Downsampled points fed so far."""
        return self._seen

    @property
    def active_points(self) -> int:
        """Size of the active set (the per-step work)."""
        return len(self._P)

    def to_json(self) -> dict:
        """The planar map as a JSON-ready dict (schema in docs/PLANES.md)."""
        c = self.config
        return {
            "schema": SCHEMA,
            "convention": "normal . x = offset (map frame); rectangle = center + a u + b v",
            "sigma_m": c.sigma_m,
            "voxel_m": c.voxel_m,
            "steps": self._step,
            "points_seen": self._seen,
            "explained_fraction": self.explained_fraction,
            "count": len(self._ids),
            "planes": [p.as_dict() for p in self.planes],
        }

    @property
    def steps(self) -> int:
        """Updates applied so far (the map changes with each)."""
        return self._step

    def update(self, points_map: np.ndarray, origin_map: np.ndarray) -> bool:
        """One online EM step with new points (N, 3) seen from the sensor at ``origin_map``.

        Returns False when the update was skipped: bad input, no finite point, or
        (keyframe policy) the sensor moved less than ``keyframe_distance_m`` since the last
        applied update. The same as :meth:`prepare` then :meth:`apply` (which
        :class:`lidar_registration.planes_worker.PlanarMapWorker` runs in two processes).
        """
        batch = self.prepare(points_map, origin_map)
        if batch is None:
            return False
        self.apply(batch)
        return True

    def prepare(self, points_map: np.ndarray, origin_map: np.ndarray,
                subsample: bool = True) -> PlanarBatch | None:
        """The first half of :meth:`update`: the keyframe policy and (``subsample``) the
        voxel subsample of the new points (None: skipped; else :meth:`apply` subsamples).
        Needs only the policy's state (last keyframe, map origin), not the surfaces."""
        t0 = time.perf_counter()
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        origin = np.asarray(origin_map, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(origin)):
            LOG.warning("planar map: non-finite sensor origin, update skipped")
            return None
        kd = self.config.keyframe_distance_m
        if self._last_key is not None and kd > 0:
            moved = float(np.linalg.norm(origin - self._last_key))
            skip_ok = 0 < self.config.keyframe_max_skip <= self._skipped and moved >= 0.25 * kd
            if moved < kd and not skip_ok:
                self._skipped += 1
                return None
        self._skipped = 0
        pts = np.compress(finite_rows(pts), pts, axis=0)
        if len(pts) == 0:
            return None
        self._last_key = origin.copy()
        if self._origin is None:
            self._origin = origin.copy()
        new = pts - self._origin
        if subsample:
            new = voxel_downsample(new, self.config.voxel_m)
        return PlanarBatch(points_local=new, viewpoint=origin - self._origin,
                           map_origin=self._origin.copy(), subsampled=subsample,
                           prepare_s=time.perf_counter() - t0)

    def apply(self, batch: PlanarBatch) -> None:
        """The second half of :meth:`update`: the EM step and the model selection with a
        prepared batch (batches in the order :meth:`prepare` made them)."""
        t0 = time.perf_counter() - batch.prepare_s
        if self._origin is None:
            self._origin = np.asarray(batch.map_origin, np.float64).copy()
        viewpoint = np.asarray(batch.viewpoint, np.float64)
        new = batch.points_local
        if not batch.subsampled:
            new = voxel_downsample(new, self.config.voxel_m)
        self._seen += len(new)
        self._P = np.vstack([self._P, new])
        self._ml_id = np.concatenate([self._ml_id, np.full(len(new), -2, np.int64)])
        self._count = np.concatenate([self._count, np.zeros(len(new), np.int64)])
        self._age = np.concatenate([self._age, np.zeros(len(new), np.int64)])
        # bounds of the active set for the candidate test (retirement only shrinks the set:
        # stale bounds give a superset of the candidates, which the pair test then narrows)
        self._bounds = (np.array([self._P[:, k].min() for k in range(3)]),
                        np.array([self._P[:, k].max() for k in range(3)])) if len(self._P) \
            else (np.zeros(3), np.zeros(3))
        t1 = time.perf_counter()
        prev_ml = self._ml_id.copy()
        for _ in range(self.config.em_iterations):
            cand, R, ml_idx = self._e_step()
            changed = self._changed_planes(ml_idx, prev_ml, cand)
            self._m_step(cand, R, ml_idx, changed)
            prev_ml = self._ids_of(ml_idx)
        t2 = time.perf_counter()
        # new seeds carry their own fit (statistics, geometry): merging and removal need no
        # E/M pass first; the E-step after the structural changes serves the retirement
        structural = self._seed(viewpoint, ml_idx)
        structural |= self._merge()
        structural |= self._remove_unsupported()
        t3 = time.perf_counter()
        if structural:  # surfaces were added, merged or removed: correspondences are stale
            cand, R, ml_idx = self._e_step()
        self._retire(cand, R, ml_idx)
        self._step += 1
        t4 = time.perf_counter()
        self.last_timing = {
            "downsample_s": t1 - t0, "em_s": t2 - t1, "model_selection_s": t3 - t2,
            "retire_s": t4 - t3, "total_s": t4 - t0, "active": len(self._P),
            "planes": len(self._ids),
        }

    # ------------------------------------------------------------------ internals
    def _support(self) -> np.ndarray:
        idx = self._index_of(self._ml_id)
        active = np.bincount(idx[idx >= 0], minlength=len(self._ids))
        return self._fcount + active

    def _index_of(self, ids: np.ndarray) -> np.ndarray:
        """Plane indices of ids (-1 for non-flat / unknown)."""
        out = np.full(len(ids), -1, np.int64)
        if len(self._ids) == 0 or len(ids) == 0:
            return out
        order = np.argsort(self._ids)
        sorted_ids = self._ids[order]
        pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
        hit = sorted_ids[pos] == ids
        out[hit] = order[pos[hit]]
        return out

    def _ids_of(self, idx: np.ndarray) -> np.ndarray:
        return np.where(idx >= 0, self._ids[np.maximum(idx, 0)] if len(self._ids) else -1, -1)

    def _candidates(self) -> np.ndarray:
        """Surfaces whose rectangle (bounding sphere) can reach the active points."""
        J = len(self._ids)
        if J == 0 or len(self._P) == 0:
            return np.zeros(0, np.int64)
        lo, hi = self._bounds
        reach = np.linalg.norm(self._half, axis=1) + self.config.extent_margin_m
        reach += 6 * self.config.sigma_m
        gap = np.maximum(lo - self._center, 0) + np.maximum(self._center - hi, 0)
        return np.flatnonzero(np.linalg.norm(gap, axis=1) <= reach)

    def _pairs(self, cand: np.ndarray):
        """(point index, candidate position, x, y, z of the point) of the pairs with the
        point inside the candidate's bounding box grown by the reach of the likelihood (a
        sparse E-step). 1-D arrays throughout (2-D gathers are several times slower)."""
        c = self.config
        P = self._P
        reach = c.extent_margin_m + 6.0 * c.sigma_m
        corners = self._corners(cand)
        lo = corners.min(axis=1) - reach
        hi = corners.max(axis=1) + reach
        order = np.argsort(P[:, 0], kind="stable")
        xs, ys, zs = (P[:, k][order] for k in range(3))   # sorted 1-D copies
        start = np.searchsorted(xs, lo[:, 0], side="left")
        stop = np.searchsorted(xs, hi[:, 0], side="right")
        # all (point, surface) pairs of the x-slabs at once, then the y / z test
        lengths = np.maximum(stop - start, 0)
        kk = np.repeat(np.arange(len(cand)), lengths)
        pos = np.arange(len(kk)) + np.repeat(
            start - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        y, z = ys[pos], zs[pos]
        inside = (y >= lo[:, 1][kk]) & (y <= hi[:, 1][kk])
        inside &= (z >= lo[:, 2][kk]) & (z <= hi[:, 2][kk])
        pos, kk = pos[inside], kk[inside]
        return order[pos], kk, xs[pos], y[inside], z[inside]

    def _e_step(self):
        """Soft correspondences of the active points: (candidates, R, ML index); R is the
        sparse (N, K) responsibility matrix as pairs (point, candidate position, value)."""
        cand = self._candidates()
        N = len(self._P)
        if len(cand) == 0:
            self._pbest = np.ones(N)
            empty = np.zeros(0, np.int64)
            return cand, (empty, empty, np.zeros(0)), np.full(N, -1, np.int64)
        c = self.config
        ii, kk, x, y, z = self._pairs(cand)
        # squared distance of each pair to its (margin-grown) rectangle: projections of the
        # pair's point on the candidate's axes about its centre (per-candidate 1-D gathers)
        ctr = self._center[cand]

        def project(axes):
            off = np.einsum("kc,kc->k", axes, ctr)
            return x * axes[:, 0][kk] + y * axes[:, 1][kk] + z * axes[:, 2][kk] - off[kk]

        h = project(self._n[cand])
        a = np.abs(project(self._u[cand]))
        b = np.abs(project(self._v[cand]))
        margin = np.where(self._closed[cand], 0.0, c.extent_margin_m)
        du = np.maximum(a - (self._half[cand, 0] + margin)[kk], 0.0)
        dv = np.maximum(b - (self._half[cand, 1] + margin)[kk], 0.0)
        logl = -0.5 * (h * h + du * du + dv * dv) / c.sigma_m ** 2
        top = np.full(N, self._log_star)
        np.maximum.at(top, ii, logl)
        L = np.exp(logl - top[ii])
        L_star = np.exp(self._log_star - top)
        denom = L_star + np.bincount(ii, weights=L, minlength=N)
        r = L / denom[ii]
        R = (ii, kk, r)   # sparse responsibilities as pairs: few surfaces per point
        pbest = np.zeros(N)
        np.maximum.at(pbest, ii, r)
        best = np.full(N, -1, np.int64)
        hit = r >= pbest[ii]
        best[ii[hit]] = kk[hit]
        p_star = L_star / denom
        ml = np.where((best >= 0) & (pbest > p_star), cand[np.maximum(best, 0)], -1)
        self._pbest = np.where(ml >= 0, pbest, p_star)
        return cand, R, ml

    def _changed_planes(self, ml_idx, prev_ml_id, cand) -> np.ndarray:
        """Surfaces whose most-likely correspondences changed (the 'active' surfaces)."""
        changed = np.zeros(len(self._ids), bool)
        new_ids = self._ids_of(ml_idx)
        diff = new_ids != prev_ml_id
        changed[ml_idx[diff & (ml_idx >= 0)]] = True
        old = self._index_of(prev_ml_id[diff])
        changed[old[old >= 0]] = True
        return changed

    def _m_step(self, cand, R, ml_idx, refit) -> None:
        """Weighted plane fits (frozen + active statistics) of the surfaces to re-estimate."""
        if len(cand) == 0:
            return
        sel = refit[cand]
        if not np.any(sel):
            return
        k = cand[sel]
        ii, kk, r = R
        use = sel[kk]
        col = np.cumsum(sel) - 1                   # candidate position -> refit position
        W, S1, S2 = _pair_sums(ii[use], col[kk[use]], r[use], self._P, len(k))
        W, S1, S2 = self._fW[k] + W, self._fS1[k] + S1, self._fS2[k] + S2
        ok = W > 3.0
        k, W, S1, S2 = k[ok], W[ok], S1[ok], S2[ok]
        if len(k) == 0:
            return
        self._tW[k], self._tS1[k], self._tS2[k] = W, S1, S2
        mu, vals, vecs = _fit_scatter(W, S1, S2)
        self._set_geometry(k, mu, vals, vecs, ml_idx)

    def _set_geometry(self, k, mu, vals, vecs, ml_idx, extra_points=None) -> None:
        """New normal/axes/extent of surfaces k from their fit and their support.

        The extent is the bounding rectangle (in the new axes) of the surface's hull points
        (its 8 extreme support points in the directions +-u, +-v, +-u+-v, kept from earlier
        steps: constant memory) and of the active points whose most likely surface it is.
        """
        n = vecs[:, :, 0]
        u = vecs[:, :, 2]
        n *= np.where(np.einsum("kc,kc->k", n, self._n[k]) < 0, -1.0, 1.0)[:, None]
        u *= np.where(np.einsum("kc,kc->k", u, self._u[k]) < 0, -1.0, 1.0)[:, None]
        v = np.c_[n[:, 1] * u[:, 2] - n[:, 2] * u[:, 1], n[:, 2] * u[:, 0] - n[:, 0] * u[:, 2],
                  n[:, 0] * u[:, 1] - n[:, 1] * u[:, 0]]             # n x u
        K = len(k)
        hull = self._hull[k]
        if extra_points is not None:
            hull = np.concatenate([hull, extra_points], axis=1)
        pts = hull.reshape(-1, 3)
        grp = np.repeat(np.arange(K), hull.shape[1])
        pos = np.full(len(self._ids), -1, np.int64)
        pos[k] = np.arange(K)
        if len(ml_idx):
            sup = np.flatnonzero((ml_idx >= 0) & (pos[np.maximum(ml_idx, 0)] >= 0))
            pts = np.vstack([pts, np.take(self._P, sup, axis=0)])
            grp = np.concatenate([grp, pos[ml_idx[sup]]])
        px, py, pz = (np.ascontiguousarray(pts[:, m]) for m in range(3))

        def project(axes):      # (pts - mu[grp]) . axes[grp] with 1-D gathers
            off = np.einsum("kc,kc->k", axes, mu)
            return px * axes[:, 0][grp] + py * axes[:, 1][grp] + pz * axes[:, 2][grp] - off[grp]

        a, b = project(u), project(v)
        amin, amax = np.full(K, np.inf), np.full(K, -np.inf)
        bmin, bmax = np.full(K, np.inf), np.full(K, -np.inf)
        np.minimum.at(amin, grp, a)
        np.maximum.at(amax, grp, a)
        np.minimum.at(bmin, grp, b)
        np.maximum.at(bmax, grp, b)
        # the extreme point of each surface in each hull direction (a per-direction argmax
        # per group: the group maximum by maximum.at, then a point attaining it)
        new_hull = np.zeros((K, len(_HULL_DIRS), 3))
        for m, (du, dv) in enumerate(_HULL_DIRS):
            score = a * du + b * dv if du and dv else (a * du if du else b * dv)
            best = np.full(K, -np.inf)
            np.maximum.at(best, grp, score)
            hit = np.flatnonzero(score == best[grp])
            new_hull[grp[hit], m] = np.take(pts, hit, axis=0)
        self._hull[k] = new_hull
        self._n[k], self._u[k], self._v[k], self._mu[k] = n, u, v, mu
        self._center[k] = mu + 0.5 * (amin + amax)[:, None] * u + 0.5 * (bmin + bmax)[:, None] * v
        self._half[k] = np.c_[0.5 * (amax - amin), 0.5 * (bmax - bmin)]
        self._rms[k] = np.sqrt(vals[:, 0])

    def _corners(self, k) -> np.ndarray:
        hu = self._half[k, 0:1] * self._u[k]
        hv = self._half[k, 1:2] * self._v[k]
        c = self._center[k]
        return np.stack([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv], axis=1)

    # ------------------------------------------------------------- model selection
    def _append_planes(self, count: int) -> np.ndarray:
        J = len(self._ids)
        self._ids = np.concatenate([self._ids, self._next_id + np.arange(count)])
        self._next_id += count
        for name, shape in (("_n", (3,)), ("_u", (3,)), ("_v", (3,)), ("_mu", (3,)),
                            ("_center", (3,)), ("_half", (2,)), ("_rms", ()), ("_fW", ()),
                            ("_fS1", (3,)), ("_fS2", (3, 3)), ("_tW", ()), ("_tS1", (3,)),
                            ("_tS2", (3, 3)), ("_hull", (8, 3))):
            arr = getattr(self, name)
            setattr(self, name, np.concatenate([arr, np.zeros((count, *shape))]))
        self._fcount = np.concatenate([self._fcount, np.zeros(count, np.int64)])
        self._closed = np.concatenate([self._closed, np.zeros(count, bool)])
        self._born = np.concatenate([self._born, np.full(count, self._step, np.int64)])
        return np.arange(J, J + count)

    def _keep_planes(self, keep: np.ndarray, remap_to: np.ndarray | None = None) -> None:
        """Keep surfaces by mask; points of dropped ones go to ``remap_to`` ids or non-flat."""
        for name in ("_ids", "_n", "_u", "_v", "_mu", "_center", "_half", "_rms", "_fW",
                     "_fS1", "_fS2", "_tW", "_tS1", "_tS2", "_fcount", "_born", "_hull",
                     "_closed"):
            setattr(self, name, getattr(self, name)[keep])
        if remap_to is None:
            lost = self._index_of(self._ml_id) < 0
            self._ml_id[lost & (self._ml_id >= 0)] = -1

    def _ransac(self, P: np.ndarray, thresh: float):
        """Best plane (n, d) of P by vectorised RANSAC, refined on its inliers."""
        c = self.config
        if len(P) < 3:
            return None
        hyp = P if len(P) <= 1500 else np.take(
            P, self._rng.choice(len(P), 1500, replace=False), axis=0)
        idx = self._rng.integers(0, len(P), (c.seed_ransac_iterations, 3))
        a, b, cc = (np.take(P, idx[:, m], axis=0) for m in range(3))
        e, f = b - a, cc - a
        nrm = np.stack([e[:, 1] * f[:, 2] - e[:, 2] * f[:, 1],           # e x f
                        e[:, 2] * f[:, 0] - e[:, 0] * f[:, 2],
                        e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]], axis=1)
        norm = np.sqrt(np.einsum("kc,kc->k", nrm, nrm))
        good = norm > 1e-6
        if not np.any(good):
            return None
        nrm = np.compress(good, nrm, axis=0) / norm[good, None]
        d = np.einsum("kc,kc->k", nrm, np.compress(good, a, axis=0))
        # inlier counts of the hypotheses on blocks of rows: OpenBLAS runs a product above
        # 2**18 multiply-adds on all its threads, and on the shared cores that hand-over
        # cost twice the product itself (seeding 3.8 -> 2.4 s on the 30 s drive's keyframes)
        counts = np.zeros(len(d), np.int64)
        step = max(1, _BLAS_SERIAL_MNK // (3 * len(d)))
        for i in range(0, len(hyp), step):
            dist = hyp[i:i + step] @ nrm.T
            dist -= d
            np.abs(dist, out=dist)
            counts += np.count_nonzero(dist < thresh, axis=0)
        best = int(np.argmax(counts))
        n, d = nrm[best], d[best]
        for _ in range(2):
            inl = np.abs(P @ n - d) < thresh
            if np.count_nonzero(inl) < 3:
                return None
            q = np.compress(inl, P, axis=0)
            mu = np.ones(len(q)) @ q / len(q)
            q -= mu
            n_new = np.linalg.eigh(q.T @ q)[1][:, 0]    # the normal: least scatter
            n = n_new if n_new @ n >= 0 else -n_new
            d = n @ mu
        return n, d, np.abs(P @ n - d) < thresh

    def _component(self, Q: np.ndarray, n: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
        """Mask of the largest 2-D connected component of in-plane points Q.

        The cell grows with the median range so that the scan lines of a far surface
        connect.
        """
        c = self.config
        ray = Q - viewpoint
        rng_m = float(np.sqrt(np.median(np.einsum("nc,nc->n", ray, ray))))
        cell = max(c.seed_cell_m, c.seed_cell_per_m * rng_m)
        # in-plane axes: n x ref, n x e1 (ref = x, or y for a normal near x)
        e1 = np.array([0.0, n[2], -n[1]]) if abs(n[0]) < 0.9 else np.array([-n[2], 0.0, n[0]])
        e1 /= np.sqrt(e1 @ e1)
        e2 = np.array([n[1] * e1[2] - n[2] * e1[1], n[2] * e1[0] - n[0] * e1[2],
                       n[0] * e1[1] - n[1] * e1[0]])
        s1, s2 = Q @ e1, Q @ e2
        i1 = np.floor((s1 - s1.min()) / cell).astype(np.int64)
        i2 = np.floor((s2 - s2.min()) / cell).astype(np.int64)
        shape = (int(i1.max()) + 1, int(i2.max()) + 1)
        if shape[0] * shape[1] > 4_000_000:
            return np.ones(len(Q), bool)
        grid = np.zeros(shape, bool)
        grid[i1, i2] = True
        labels, nlab = ndimage.label(grid, structure=np.ones((3, 3)))
        lab = labels[i1, i2]
        best = np.argmax(np.bincount(lab, minlength=nlab + 1)[1:]) + 1
        return lab == best

    def _seed(self, viewpoint: np.ndarray, ml_idx: np.ndarray) -> bool:
        """Seed new surfaces from the unexplained active points. True if any was added.

        A seed is fitted in a ``seed_radius_m`` neighbourhood of a random unexplained
        point; while that fit is too thick (a curved surface: a façade along a bend), again
        in half the radius around the same point, down to ``seed_min_radius_m``.
        """
        c = self.config
        pool = np.flatnonzero(ml_idx < 0)
        Ppool = self._P[pool]                  # coordinates of the pool (kept in step)
        added = False
        thresh = 2.5 * c.sigma_m
        failures = 0
        centre, radius = None, c.seed_radius_m
        for _ in range(2 * c.seed_max_per_step):
            if len(pool) < c.seed_min_points or failures >= 2:
                break
            # a local neighbourhood of a random unexplained point: surfaces seed as tiles
            if centre is None:
                centre, radius = Ppool[self._rng.integers(len(pool))], c.seed_radius_m
            rel = Ppool - centre
            near = np.einsum("nc,nc->n", rel, rel) <= radius ** 2
            near_idx = np.flatnonzero(near)
            found = self._ransac(np.take(Ppool, near_idx, axis=0), thresh)
            if found is None:
                failures += 1
                if len(near_idx) < c.seed_min_points:
                    pool, Ppool = pool[~near], np.compress(~near, Ppool, axis=0)
                centre = None
                continue
            n, d, inl_near = found
            inl_idx = near_idx[inl_near]
            comp = self._component(np.take(Ppool, inl_idx, axis=0), n, viewpoint)
            members = pool[inl_idx[comp]]
            if len(members) < c.seed_min_points:
                # not enough connected support: drop these hypothesis inliers from the pool
                drop = np.ones(len(pool), bool)
                drop[inl_idx] = False
                pool, Ppool = pool[drop], np.compress(drop, Ppool, axis=0)
                failures += 1
                centre = None
                continue
            Q = np.take(self._P, members, axis=0)
            W = np.full(1, float(len(Q)))
            QS1, QS2 = np.ones(len(Q)) @ Q, Q.T @ Q
            mu, vals, vecs = _fit_scatter(W, QS1[None], QS2[None])
            if np.sqrt(vals[0, 0]) > c.seed_max_rms_factor * c.sigma_m \
                    and 0.5 * radius >= c.seed_min_radius_m:
                radius *= 0.5                       # curved? try a smaller tile here
                continue
            centre = None
            keep = np.ones(len(pool), bool)
            keep[inl_idx[comp]] = False
            pool, Ppool = pool[keep], np.compress(keep, Ppool, axis=0)
            ray = Q - viewpoint
            incidence = np.abs(ray @ vecs[0, :, 0]) / np.maximum(
                np.sqrt(np.einsum("nc,nc->n", ray, ray)), 1e-9)
            if np.sqrt(vals[0, 1]) < c.seed_min_width_m \
                    or np.sqrt(vals[0, 0]) > c.seed_max_rms_factor * c.sigma_m \
                    or np.median(incidence) < c.seed_min_incidence:
                # a line-like group (pole, edge), a thick slab of clutter, or scan lines of
                # far surfaces seen edge-on (one ring across several walls)
                failures += 1
                continue
            failures = 0
            k = self._append_planes(1)
            nrm = vecs[0, :, 0]
            if nrm @ (viewpoint - mu[0]) < 0:
                vecs[0, :, 0] *= -1
            self._n[k] = vecs[0, :, 0]
            self._u[k] = vecs[0, :, 2]
            self._hull[k] = mu[0]
            self._set_geometry(k, mu, vals, vecs, np.zeros(0, np.int64), Q[None])
            self._tW[k], self._tS1[k], self._tS2[k] = W, QS1, QS2
            added = True
        return added

    def _merge(self) -> bool:
        """Merge near-coplanar neighbouring surfaces (union of their statistics)."""
        c = self.config
        cand = self._candidates()
        if len(cand) < 2:
            return False
        n, mu, ctr = self._n[cand], self._mu[cand], self._center[cand]
        hull = self._hull[cand]                                  # (K, 8, 3)
        beta = np.einsum("kc,kc->k", n, mu)
        # largest distance of the hull points of i to the plane of j
        off = np.abs(np.einsum("imc,jc->ijm", hull, n) - beta[None, :, None]).max(axis=2)
        close = (np.abs(n @ n.T) >= np.cos(np.deg2rad(c.merge_angle_deg))) \
            & ((off < c.merge_offset_m) | (off.T < c.merge_offset_m))
        np.fill_diagonal(close, False)
        if not np.any(close):
            return False
        # rectangle overlap (grown by the gap): hull points of i against the rectangle of j
        half = self._half[cand]
        rel = hull[:, None, :, :] - ctr[None, :, None, :]      # (i, j, 8, 3)
        a = np.einsum("ijmc,jc->ijm", rel, self._u[cand])
        b = np.einsum("ijmc,jc->ijm", rel, self._v[cand])
        g = c.merge_gap_m
        overlap = (a.min(axis=2) <= half[None, :, 0] + g) \
            & (a.max(axis=2) >= -half[None, :, 0] - g) \
            & (b.min(axis=2) <= half[None, :, 1] + g) & (b.max(axis=2) >= -half[None, :, 1] - g)
        close &= overlap | overlap.T
        if not np.any(close):
            return False
        # the joint fit of each pair must stay flat
        ii, jj = np.nonzero(np.triu(close | close.T, 1))
        _, vals, _ = _fit_scatter(self._tW[cand[ii]] + self._tW[cand[jj]],
                                  self._tS1[cand[ii]] + self._tS1[cand[jj]],
                                  self._tS2[cand[ii]] + self._tS2[cand[jj]])
        # ... and about as flat as its parts (a step such as a curb between two parallel
        # surfaces makes the joint fit much thicker than the pooled fits of the parts)
        wi, wj = self._tW[cand[ii]], self._tW[cand[jj]]
        pooled = (wi * self._rms[cand[ii]] ** 2 + wj * self._rms[cand[jj]] ** 2) / (wi + wj)
        flat = (np.sqrt(vals[:, 0]) <= c.merge_max_rms_factor * c.sigma_m) \
            & (vals[:, 0] <= c.merge_max_var_ratio * np.maximum(pooled, (c.sigma_m / 3) ** 2))
        ii, jj = ii[flat], jj[flat]
        if len(ii) == 0:
            return False
        lab = self._merge_groups(cand, ii, jj, vals[flat, 0])
        sizes = np.bincount(lab)
        groups = np.flatnonzero(sizes > 1)
        keep = np.ones(len(self._ids), bool)
        for g_lab in groups:
            members = cand[lab == g_lab]
            head = members[np.argmin(self._ids[members])]
            others = members[members != head]
            W = self._tW[members].sum()
            S1 = self._tS1[members].sum(axis=0)
            S2 = self._tS2[members].sum(axis=0)
            hull_all = self._hull[members].reshape(1, -1, 3)
            self._fW[head] = self._fW[members].sum()
            self._fS1[head] = self._fS1[members].sum(axis=0)
            self._fS2[head] = self._fS2[members].sum(axis=0)
            self._fcount[head] = self._fcount[members].sum()
            self._born[head] = self._born[members].min()
            self._tW[head], self._tS1[head], self._tS2[head] = W, S1, S2
            mu_h, vals, vecs = _fit_scatter(np.array([W]), S1[None], S2[None])
            hk = np.array([head])
            self._set_geometry(hk, mu_h, vals, vecs, np.zeros(0, np.int64), hull_all)
            head_id = self._ids[head]
            for o in others:
                self._ml_id[self._ml_id == self._ids[o]] = head_id
                self.merged_into[int(self._ids[o])] = int(head_id)
            keep[others] = False
        self._keep_planes(keep, remap_to=np.zeros(0))
        return True

    def _merge_groups(self, cand, ii, jj, joint_var) -> np.ndarray:
        """Group label per candidate: the flat pairs (ii, jj) are joined greedily, flattest
        first, and a join of two groups is kept only if the fit of the *whole* union passes
        the pair tests (flat, variance within ``merge_max_var_ratio`` of the pooled one):
        chains of pairwise-flat merges (road piece - road piece - sidewalk across a kerb)
        otherwise made one thick surface. A loop over the candidate pairs (tens), not
        points."""
        c = self.config
        root = np.arange(len(cand))
        gW, gS1, gS2 = self._tW[cand].copy(), self._tS1[cand].copy(), self._tS2[cand].copy()
        gV = self._tW[cand] * self._rms[cand] ** 2           # sum of w * var of the parts

        def find(x):
            while root[x] != x:
                root[x] = root[root[x]]
                x = root[x]
            return x

        for p in np.argsort(joint_var, kind="stable"):
            a, b = find(ii[p]), find(jj[p])
            if a == b:
                continue
            W = gW[a] + gW[b]
            S1, S2 = gS1[a] + gS1[b], gS2[a] + gS2[b]
            mu, vals, vecs = _fit_scatter(np.array([W]), S1[None], S2[None])
            var = vals[0, 0]
            pooled = (gV[a] + gV[b]) / W
            # each side's centroid must lie on the joint plane (within 2 sigma): a small road
            # piece joined to large sidewalks across a kerb hardly moves the joint variance,
            # but sits about a kerb height off the joint plane
            n, beta = vecs[0, :, 0], vecs[0, :, 0] @ mu[0]
            side = np.abs(np.array([n @ gS1[a] / gW[a], n @ gS1[b] / gW[b]]) - beta)
            if np.sqrt(var) <= c.merge_max_rms_factor * c.sigma_m \
                    and np.all(side <= 2.0 * c.sigma_m) \
                    and var <= c.merge_max_var_ratio * max(pooled, (c.sigma_m / 3) ** 2):
                root[b] = a
                gW[a], gS1[a], gS2[a], gV[a] = W, S1, S2, gV[a] + gV[b]
        return np.array([find(x) for x in range(len(cand))])

    def _remove_unsupported(self) -> bool:
        c = self.config
        if len(self._ids) == 0:
            return False
        old = (self._step - self._born) >= c.remove_after_steps
        weak = self._support() < c.min_support_points
        thick = self._rms > c.max_rms_factor * c.sigma_m
        # a surface getting thick has grown onto a curved part (terrain undulation): it
        # keeps what it has and stops growing; unexplained points beyond it seed anew
        # (only established surfaces: a young seed's rms is not yet meaningful)
        self._closed = old & (self._rms > c.close_rms_factor * c.sigma_m)
        drop = (old & weak) | thick
        if np.any(drop):
            self._keep_planes(~drop)
            return True
        return False

    def _retire(self, cand, R, ml_idx) -> None:
        """Per-point counters; fold settled / expired points into the frozen statistics."""
        c = self.config
        ml_id = self._ids_of(ml_idx)
        # a new point counts its first settled E-step; an old one each step it kept its surface
        same = ((ml_id == self._ml_id) | (self._ml_id == -2)) & (ml_id >= 0)
        settled = self._pbest >= c.settled_probability
        self._count = np.where(same & settled, self._count + 1, 0)
        self._ml_id = ml_id
        self._age += 1
        retire = (self._count >= c.freeze_after) | (self._age >= c.max_point_age)
        n_keep = int(np.count_nonzero(~retire))
        if n_keep > c.max_active_points:
            keep_idx = np.flatnonzero(~retire)
            oldest = keep_idx[np.argsort(-self._age[keep_idx], kind="stable")]
            retire[oldest[: n_keep - c.max_active_points]] = True
        if np.any(retire) and len(cand):
            ii, kk, r = R
            use = retire[ii]
            W, S1, S2 = _pair_sums(ii[use], kk[use], r[use], self._P, len(cand))
            self._fW[cand] += W
            self._fS1[cand] += S1
            self._fS2[cand] += S2
            m = ml_idx[retire]
            self._fcount += np.bincount(m[m >= 0], minlength=len(self._ids))
        self._retired_nonflat += int(np.count_nonzero(retire & (ml_idx < 0)))
        keep = ~retire
        self._P, self._ml_id = self._P[keep], self._ml_id[keep]
        self._count, self._age = self._count[keep], self._age[keep]


def planes_to_markers(planes: list[Plane], frame_id: str, stamp_ns: int):
    """visualization_msgs/MarkerArray: a DELETEALL, then one thin CUBE per surface (id = id).

    Vectorised: the orientations (one ``Rotation.from_matrix`` on the stacked (u, v, n)
    frames), colours and scales are computed for all surfaces at once, and the parts
    every marker has alike (header, lifetime, the empty texture and mesh) are one shared
    object each, so a marker costs one message constructor.
    """
    from scipy.spatial.transform import Rotation

    from lidar_registration import msgs

    Marker = msgs.get_type("visualization_msgs/msg/Marker")
    MarkerArray = msgs.get_type("visualization_msgs/msg/MarkerArray")
    Pose = msgs.get_type("geometry_msgs/msg/Pose")
    Point = msgs.get_type("geometry_msgs/msg/Point")
    Quaternion = msgs.get_type("geometry_msgs/msg/Quaternion")
    Vector3 = msgs.get_type("geometry_msgs/msg/Vector3")
    ColorRGBA = msgs.get_type("std_msgs/msg/ColorRGBA")
    header = msgs.make_header(stamp_ns, frame_id)
    lifetime = msgs.get_type("builtin_interfaces/msg/Duration")(sec=0, nanosec=0)
    texture = msgs.get_type("sensor_msgs/msg/CompressedImage")(
        header=msgs.make_header(0, ""), format="", data=np.zeros(0, np.uint8))
    mesh_file = msgs.get_type("visualization_msgs/msg/MeshFile")(
        filename="", data=np.zeros(0, np.uint8))

    def marker(mid, action, pose, scale, color):
        return Marker(
            header=header, ns="planes", id=mid, type=Marker.CUBE, action=action, pose=pose,
            scale=scale, color=color, lifetime=lifetime, frame_locked=False, points=[],
            colors=[], texture_resource="", texture=texture, uv_coordinates=[], text="",
            mesh_resource="", mesh_file=mesh_file, mesh_use_embedded_materials=False)

    identity = Pose(position=Point(x=0.0, y=0.0, z=0.0),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    out = [marker(0, Marker.DELETEALL, identity, Vector3(x=1.0, y=1.0, z=1.0),
                  ColorRGBA(r=0.0, g=0.0, b=0.0, a=0.0))]
    if not planes:
        return MarkerArray(markers=out)
    ids = np.array([p.id for p in planes], np.int64)
    centre = np.array([p.center for p in planes], float).tolist()
    frames = np.stack([np.column_stack([p.axis_u, p.axis_v, p.normal]) for p in planes])
    quat = Rotation.from_matrix(frames).as_quat().tolist()
    scale = np.maximum(np.array([p.extent for p in planes], float), 1e-3).tolist()
    hue = (ids * 0.618034) % 1.0
    rgb = (0.5 + 0.5 * np.cos(2 * np.pi * (hue[:, None] + np.array([0, 1 / 3, 2 / 3])))
           ).tolist()
    for mid, c, q, sc, col in zip(ids.tolist(), centre, quat, scale, rgb, strict=True):
        pose = Pose(position=Point(x=c[0], y=c[1], z=c[2]),
                    orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
        out.append(marker(mid, Marker.ADD, pose, Vector3(x=sc[0], y=sc[1], z=0.02),
                          ColorRGBA(r=col[0], g=col[1], b=col[2], a=0.6)))
    return MarkerArray(markers=out)
