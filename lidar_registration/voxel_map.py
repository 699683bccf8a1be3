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
  ``np.searchsorted``, insertion of new voxels by one masked copy (O(M + k)).
- slot storage ``_points (capacity, K, 3)`` float64, ``_count (capacity,)``,
  ``_tag (capacity, K)`` int32 (a caller-supplied id per point, e.g. the keyframe index,
  used to remove points later), ``_dynamic (capacity, K)`` bool.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from lidar_registration.arrays import finite_rows

__all__ = ["VoxelMapConfig", "VoxelHashMap"]

_log = logging.getLogger(__name__)

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
# insert(): a scan's voxel index relative to its own minimum, 13 bits per axis (2 km at
# 0.25 m), packed above the point's index (24 bits): one int64 whose value sort (several
# times faster than an argsort) groups the points by voxel and carries their order
_LBITS = 13
_IBITS = 63 - 3 * _LBITS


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
    keys = u[:, 0] << (2 * _BITS)
    keys |= u[:, 1] << _BITS
    keys |= u[:, 2]
    return keys


def _unpack(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_pack`."""
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK],
                    axis=1) - _HALF


def _insert_sorted(keys: np.ndarray, slots: np.ndarray, pos: np.ndarray,
                   new_keys: np.ndarray, new_slots: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``np.insert(keys, pos, new_keys)`` and ``np.insert(slots, pos, new_slots)`` for
    ascending ``pos`` (the new keys' ``searchsorted`` positions, in key order): the new
    entries go to ``pos + arange(k)``, the old ones to the rest (one mask for both
    arrays; ~2x faster than two ``np.insert``, whose cost grows with the map)."""
    k = len(pos)
    at = pos + np.arange(k)
    old = np.ones(len(keys) + k, bool)
    old[at] = False
    out_k = np.empty(len(keys) + k, keys.dtype)
    out_k[at] = new_keys
    out_k[old] = keys
    out_s = np.empty(len(keys) + k, slots.dtype)
    out_s[at] = new_slots
    out_s[old] = slots
    return out_k, out_s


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

    def _voxel_index(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) int64 voxel indices of points (the origin must be set)."""
        f = points - self.origin
        f *= 1.0 / self._vs
        np.floor(f, out=f)
        np.clip(f, -_HALF, _HALF - 1, out=f)
        return f.astype(np.int64)

    def voxel_keys(self, points: np.ndarray) -> np.ndarray:
        """int64 voxel keys of (N, 3) points (the origin must be set)."""
        return _pack(self._voxel_index(points))

    def _group_by_voxel(self, points: np.ndarray
                        ) -> tuple[np.ndarray, int, np.ndarray, np.ndarray, np.ndarray]:
        """``(v, imask, start, ukeys, uijk)``: the points grouped by voxel (voxels ascending
        by key), where each voxel's run starts, its map key and its voxel index (V, 3).

        ``v & imask`` is the order that groups the points (within a voxel ascending).
        A scan spanning fewer than 2**13 voxels per axis sorts one int64 per point, its
        voxel index relative to the scan's minimum packed above the point's index (a value
        sort, several times faster than an argsort): ``v`` is that sorted value, ``imask``
        selects its index bits; the local packing orders voxels as the map keys do. Larger
        extents fall back to an argsort of the map keys (``v`` the order, ``imask`` -1).
        """
        ijk = self._voxel_index(points)
        n = len(ijk)
        # per column: a min over axis 0 of an (N, 3) array is ~10x slower
        lo = np.array([ijk[:, 0].min(), ijk[:, 1].min(), ijk[:, 2].min()])
        ijk -= lo
        if int(ijk.max()) < (1 << _LBITS) and n < (1 << _IBITS):
            v = ijk[:, 0] << (2 * _LBITS + _IBITS)
            v |= ijk[:, 1] << (_LBITS + _IBITS)
            v |= ijk[:, 2] << _IBITS
            v |= np.arange(n, dtype=np.int64)
            v.sort()  # unique values: any sort kind gives the same order
            vox = v >> _IBITS
            first = np.empty(n, bool)
            first[0] = True
            np.not_equal(vox[1:], vox[:-1], out=first[1:])
            start = np.flatnonzero(first)
            u = vox[start]
            lmask = (1 << _LBITS) - 1
            uijk = np.stack([u >> (2 * _LBITS), (u >> _LBITS) & lmask, u & lmask], axis=1)
            uijk += lo
            return v, (1 << _IBITS) - 1, start, _pack(uijk), uijk
        keys = _pack(ijk + lo)
        order = np.argsort(keys)
        keys = keys[order]
        first = np.empty(n, bool)
        first[0] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        start = np.flatnonzero(first)
        ukeys = keys[start]
        return order, -1, start, ukeys, _unpack(ukeys)

    # ------------------------------------------------------------------ insert
    def insert(self, points: np.ndarray, tag: int = 0,
               dynamic: np.ndarray | None = None, finite: bool = False) -> int:
        """Insert (N, 3) points (NaN rows skipped); returns the number of points stored.

        ``tag`` is stored with every point (e.g. the keyframe index) for
        :meth:`remove_tagged`. ``dynamic`` (N,) bool marks points of moving objects:
        they are dropped when ``config.drop_dynamic`` is set, else stored and flagged
        (removable later with :meth:`remove_dynamic`). ``finite``: the caller guarantees
        there are no NaN rows (saves a pass over the points).

        Per voxel of the scan, its first ``K - count`` points (in scan order) are stored:
        the room left is computed per voxel (a full voxel takes nothing), and only the
        stored points are expanded and gathered, so apart from the grouping sort the cost
        follows the voxels and the stored points, not the scan's size.
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if dynamic is None:
            if not finite:
                points = np.compress(finite_rows(points), points, axis=0)
            dyn = None
        else:
            dyn = np.asarray(dynamic, bool).reshape(-1)
            ok = finite_rows(points)
            if self.config.drop_dynamic:
                ok &= ~dyn
            points, dyn = np.compress(ok, points, axis=0), dyn[ok]
        if len(points) == 0:
            return 0
        if self.origin is None:
            self.origin = np.floor(points[0] / self._vs) * self._vs
        n = len(points)
        v, imask, start, ukeys, uijk = self._group_by_voxel(points)
        pos = np.searchsorted(self._keys, ukeys)
        found = np.zeros(len(ukeys), bool)
        inb = pos < len(self._keys)
        found[inb] = self._keys[pos[inb]] == ukeys[inb]
        slot = np.empty(len(ukeys), np.int64)
        slot[found] = self._slot_of[pos[found]]
        new = ~found
        n_new = int(np.count_nonzero(new))
        if n_new:
            if self._n_slots + n_new > len(self._count):
                self._alloc(max(2 * len(self._count), self._n_slots + n_new))
            new_slots = np.arange(self._n_slots, self._n_slots + n_new)
            slot[new] = new_slots
            self._centre[new_slots] = (uijk[new] + 0.5) * self._vs + self.origin
            self._count[new_slots] = 0
            self._n_slots += n_new
            self._keys, self._slot_of = _insert_sorted(self._keys, self._slot_of, pos[new],
                                                       ukeys[new], new_slots)
        # per voxel: its points in the scan, the room left, what is stored
        cnt = np.diff(np.append(start, n))
        have = self._count[slot]
        take = np.minimum(cnt, self._K - have)
        sel = np.flatnonzero(take > 0)
        take = take[sel]
        stored = int(take.sum())
        if stored:
            vslot = slot[sel]
            # the stored points: ranks 0 .. take - 1 of each selected voxel's run
            first = np.cumsum(take) - take
            rank = np.arange(stored) - np.repeat(first, take)
            at = np.repeat(start[sel], take) + rank
            idx = v[at] & imask  # the points' indices
            flat = np.repeat(vslot * self._K + have[sel], take) + rank
            P = self._points.reshape(-1, 3)
            for c in range(3):  # 1-D gathers / scatters (3x faster than row indexing)
                P[flat, c] = points[:, c][idx]
            self._tag.reshape(-1)[flat] = tag
            self._dynamic.reshape(-1)[flat] = False if dyn is None else dyn[idx]
            self._count[vslot] += take.astype(np.int32)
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
        centre = np.asarray(centre, float)
        if np.isfinite(radius_m):
            # keys sort by the x index first: the voxels within the radius lie in one key
            # range (the x slab around the centre), found by two binary searches, so the
            # query does not grow with the whole map
            i_lo, i_hi = np.floor((centre[0] + np.array([-radius_m, radius_m])
                                   - self.origin[0]) / self._vs).astype(np.int64)
            i_lo, i_hi = max(int(i_lo) - 1, -_HALF), min(int(i_hi) + 1, _HALF - 1)
            k_lo = (i_lo + _HALF) << (2 * _BITS)
            k_hi = ((i_hi + _HALF) << (2 * _BITS)) | ((1 << (2 * _BITS)) - 1)
            a = int(np.searchsorted(self._keys, k_lo, side="left"))
            b = int(np.searchsorted(self._keys, k_hi, side="right"))
            cand = np.sort(self._slot_of[a:b])
        else:
            cand = np.arange(self._n_slots)
        dc = np.take(self._centre, cand, axis=0)
        dc -= centre
        d2 = np.einsum("ij,ij->i", dc, dc)
        slots = cand[(d2 <= radius_m * radius_m) & (self._count[cand] > 0)]
        K = self._K
        k = K if max_per_voxel is None else max(1, min(K, int(max_per_voxel)))
        # the first min(count, k) points of each slot, slot by slot: flat rows of the
        # (slots x K) storage, gathered one coordinate at a time (2x faster than the
        # boolean mask of (slots, k, 3); the same points in the same order)
        take = np.minimum(self._count[slots], k)
        total = int(take.sum())
        flat = np.repeat(slots * K - (np.cumsum(take) - take), take) + np.arange(total)
        P = self._points.reshape(-1, 3)
        out = np.empty((total, 3))
        for c in range(3):
            out[:, c] = P[:, c][flat]
        return out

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
        points = points[finite_rows(points)]
        if self.origin is None or len(points) == 0 or len(self._keys) == 0:
            return 0
        ukeys = np.unique(self.voxel_keys(points))
        pos = np.minimum(np.searchsorted(self._keys, ukeys), len(self._keys) - 1)
        hit = self._slot_of[pos[self._keys[pos] == ukeys]]
        mask = np.zeros((self._n_slots, self._K), bool)
        mask[hit] = True
        return self._remove_mask(mask)
