"""Voxel hash map: bounded points per voxel, memory that grows with mapped area, not time.

The map keeps at most ``max_points_per_voxel`` points in every occupied voxel of edge
``voxel_size_m``. Once a voxel is full, later points falling into it are discarded, so
driving the same streets again (or in circles) adds no memory: the footprint is bounded
by ``occupied voxels x max_points_per_voxel``, i.e. by the mapped area.

Layout (all numpy, no per-point Python loops):

- voxel keys: the integer voxel index ``floor((p - origin) / voxel_size)`` packed into
  one int64 (21 bits per axis, so +-2**20 voxels around the origin: +-104 km at 0.1 m).
  The origin is the first inserted point's voxel corner, so UTM-sized coordinates keep
  full float64 precision.
- ``_keys`` (sorted int64) with ``_slot_of`` (parallel): a sorted-array hash; lookups by
  ``np.searchsorted``, insertion of new voxels by ``np.insert`` (O(M + k) memcopy).
- slot storage ``_points (capacity, K, 3)`` float64, ``_count (capacity,)``,
  ``_tag (capacity, K)`` int32 (a caller-supplied id per point, e.g. the keyframe index,
  used to remove points later), ``_dynamic (capacity, K)`` bool.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["VoxelMapConfig", "VoxelHashMap"]

_log = logging.getLogger(__name__)

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


@dataclass(frozen=True)
class VoxelMapConfig:
    """Voxel map parameters."""

    voxel_size_m: float = 0.25
    max_points_per_voxel: int = 8
    drop_dynamic: bool = True  # points flagged dynamic on insert are not stored

    def __post_init__(self) -> None:
        if not self.voxel_size_m > 0.0:
            raise ValueError(f"voxel_size_m must be > 0, got {self.voxel_size_m}")
        if not 1 <= self.max_points_per_voxel <= 1024:
            raise ValueError(
                f"max_points_per_voxel must be in [1, 1024], got {self.max_points_per_voxel}")


def _pack(ijk: np.ndarray) -> np.ndarray:
    """Pack (N, 3) int64 voxel indices into int64 keys."""
    u = ijk + _HALF
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_pack`."""
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK],
                    axis=1) - _HALF


class VoxelHashMap:
    """A voxel hash map of 3D points with a bounded number of points per voxel."""

    def __init__(self, config: VoxelMapConfig | None = None) -> None:
        self.config = config or VoxelMapConfig()
        self._vs = float(self.config.voxel_size_m)
        self._K = int(self.config.max_points_per_voxel)
        self.origin: np.ndarray | None = None
        self._keys = np.empty(0, np.int64)
        self._slot_of = np.empty(0, np.int64)
        self._n_slots = 0
        self._n_points = 0  # running total (n_points is asked for every scan)
        self._alloc(1024)

    # ------------------------------------------------------------------ storage
    def _alloc(self, capacity: int) -> None:
        K = self._K
        pts = np.zeros((capacity, K, 3))
        cnt = np.zeros(capacity, np.int32)
        tag = np.zeros((capacity, K), np.int32)
        dyn = np.zeros((capacity, K), bool)
        cen = np.zeros((capacity, 3))
        if self._n_slots:
            n = self._n_slots
            pts[:n] = self._points[:n]
            cnt[:n] = self._count[:n]
            tag[:n] = self._tag[:n]
            dyn[:n] = self._dynamic[:n]
            cen[:n] = self._centre[:n]
        self._points, self._count, self._tag, self._dynamic, self._centre = (
            pts, cnt, tag, dyn, cen)

    @property
    def n_voxels(self) -> int:
        """Number of occupied voxels."""
        return int(np.count_nonzero(self._count[: self._n_slots]))

    @property
    def n_points(self) -> int:
        """Number of stored points."""
        return self._n_points

    @property
    def nbytes(self) -> int:
        """Bytes held by the used part of the storage (what grows with mapped area)."""
        n = self._n_slots
        per_slot = (self._points.itemsize * 3 * self._K + 4 + 4 * self._K + self._K + 24)
        return int(n * per_slot + self._keys.nbytes + self._slot_of.nbytes)

    def voxel_keys(self, points: np.ndarray) -> np.ndarray:
        """int64 voxel keys of (N, 3) points (the origin must be set)."""
        ijk = np.floor((points - self.origin) / self._vs).astype(np.int64)
        np.clip(ijk, -_HALF, _HALF - 1, out=ijk)
        return _pack(ijk)

    # ------------------------------------------------------------------ insert
    def insert(self, points: np.ndarray, tag: int = 0,
               dynamic: np.ndarray | None = None, finite: bool = False) -> int:
        """Insert (N, 3) points (NaN rows skipped); returns the number of points stored.

        ``tag`` is stored with every point (e.g. the keyframe index) for
        :meth:`remove_tagged`. ``dynamic`` (N,) bool marks points of moving objects:
        they are dropped when ``config.drop_dynamic`` is set, else stored and flagged
        (removable later with :meth:`remove_dynamic`). ``finite``: the caller guarantees
        there are no NaN rows (saves a pass over the points).
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if dynamic is None:
            if not finite:
                points = points[np.isfinite(points).all(axis=1)]
            dyn = None
        else:
            dyn = np.asarray(dynamic, bool).reshape(-1)
            ok = np.isfinite(points).all(axis=1)
            if self.config.drop_dynamic:
                ok &= ~dyn
            points, dyn = points[ok], dyn[ok]
        if len(points) == 0:
            return 0
        if self.origin is None:
            self.origin = np.floor(points[0] / self._vs) * self._vs
        keys = self.voxel_keys(points)
        # the order within a voxel is immaterial (any K of one scan's candidates): the
        # default introsort is ~5x faster than a stable sort on int64 keys
        order = np.argsort(keys)
        keys = keys[order]
        first = np.empty(len(keys), bool)
        first[0] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        start = np.flatnonzero(first)
        group = np.cumsum(first) - 1
        rank = np.arange(len(keys)) - start[group]
        # at most K candidates per voxel go further
        cand = rank < self._K
        order, group, rank = order[cand], group[cand], rank[cand]
        points = points[order]
        if dyn is not None:
            dyn = dyn[order]
        ukeys = keys[start]
        pos = np.searchsorted(self._keys, ukeys)
        found = np.zeros(len(ukeys), bool)
        inb = pos < len(self._keys)
        found[inb] = self._keys[pos[inb]] == ukeys[inb]
        slot = np.empty(len(ukeys), np.int64)
        slot[found] = self._slot_of[pos[found]]
        n_new = int(np.count_nonzero(~found))
        if n_new:
            if self._n_slots + n_new > len(self._count):
                self._alloc(max(2 * len(self._count), self._n_slots + n_new))
            new_slots = np.arange(self._n_slots, self._n_slots + n_new)
            slot[~found] = new_slots
            self._centre[new_slots] = (_unpack(ukeys[~found]) + 0.5) * self._vs + self.origin
            self._count[new_slots] = 0
            self._n_slots += n_new
            self._keys = np.insert(self._keys, pos[~found], ukeys[~found])
            self._slot_of = np.insert(self._slot_of, pos[~found], new_slots)

        pslot = slot[group]
        dest = self._count[pslot] + rank
        keep = dest < self._K
        pslot, dest = pslot[keep], dest[keep]
        self._points[pslot, dest] = points[keep]
        self._tag[pslot, dest] = tag
        self._dynamic[pslot, dest] = False if dyn is None else dyn[keep]
        # the points of one voxel are contiguous (sorted by key): count per voxel from
        # the run lengths (no second sort)
        if len(pslot):
            run = np.flatnonzero(np.r_[True, pslot[1:] != pslot[:-1]])
            self._count[pslot[run]] += np.diff(np.r_[run, len(pslot)]).astype(np.int32)
        stored = len(pslot)
        self._n_points += stored
        return stored

    # ------------------------------------------------------------------ queries
    def _valid(self, slots: np.ndarray) -> np.ndarray:
        return np.arange(self._K)[None, :] < self._count[slots][:, None]

    def points(self) -> np.ndarray:
        """All stored points, (M, 3) float64."""
        slots = np.arange(self._n_slots)
        return self._points[slots][self._valid(slots)]

    def points_with_tags(self) -> tuple[np.ndarray, np.ndarray]:
        """All stored points and their tags."""
        slots = np.arange(self._n_slots)
        valid = self._valid(slots)
        return self._points[slots][valid], self._tag[slots][valid]

    def local_map(self, centre: np.ndarray, radius_m: float,
                  max_per_voxel: int | None = None) -> np.ndarray:
        """Points of the voxels whose centre lies within ``radius_m`` of ``centre``.

        ``max_per_voxel`` (<= K) takes only the first points of each voxel (a cheap
        uniform subsampling for registration targets).
        """
        if self._n_slots == 0:
            return np.empty((0, 3))
        d2 = ((self._centre[: self._n_slots] - np.asarray(centre, float)) ** 2).sum(axis=1)
        slots = np.flatnonzero((d2 <= radius_m * radius_m) & (self._count[: self._n_slots] > 0))
        k = self._K if max_per_voxel is None else max(1, min(self._K, int(max_per_voxel)))
        valid = self._valid(slots)[:, :k]
        return self._points[slots, :k][valid]

    def voxel_centres(self) -> np.ndarray:
        """Centres of the occupied voxels."""
        n = self._n_slots
        return self._centre[:n][self._count[:n] > 0]

    # ------------------------------------------------------------------ removal
    def _remove_mask(self, mask: np.ndarray) -> int:
        """Remove points where ``mask`` (n_slots, K) is set; compacts each voxel."""
        n = self._n_slots
        valid = self._valid(np.arange(n)) & ~mask
        removed = int(self._count[:n].sum() - valid.sum())
        if removed == 0:
            return 0
        order = np.argsort(~valid, axis=1, kind="stable")  # kept points first
        self._points[:n] = np.take_along_axis(self._points[:n], order[:, :, None], axis=1)
        self._tag[:n] = np.take_along_axis(self._tag[:n], order, axis=1)
        self._dynamic[:n] = np.take_along_axis(self._dynamic[:n], order, axis=1)
        self._count[:n] = valid.sum(axis=1)
        self._n_points -= removed
        return removed

    def remove_tagged(self, tags: np.ndarray) -> int:
        """Remove every point whose tag is in ``tags``; returns the number removed.

        Emptied voxels keep their slot (and are refilled by later points), so the
        storage stays bounded by the mapped area.
        """
        n = self._n_slots
        return self._remove_mask(np.isin(self._tag[:n], np.asarray(tags, np.int32)))

    def remove_dynamic(self) -> int:
        """Remove points that were stored with the dynamic flag."""
        return self._remove_mask(self._dynamic[: self._n_slots].copy())

    def remove_near(self, points: np.ndarray) -> int:
        """Empty the voxels containing any of ``points`` (e.g. a tracked moving object)."""
        points = np.asarray(points, float).reshape(-1, 3)
        points = points[np.isfinite(points).all(axis=1)]
        if self.origin is None or len(points) == 0 or len(self._keys) == 0:
            return 0
        ukeys = np.unique(self.voxel_keys(points))
        pos = np.minimum(np.searchsorted(self._keys, ukeys), len(self._keys) - 1)
        hit = self._slot_of[pos[self._keys[pos] == ukeys]]
        mask = np.zeros((self._n_slots, self._K), bool)
        mask[hit] = True
        return self._remove_mask(mask)
