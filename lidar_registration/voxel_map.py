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
- key index: an open-addressing hash table (``_hkeys`` int64, ``_hslots`` int64, a power
  of two long, at most half full, linear probing, Fibonacci hashing), probed and filled
  for all of a scan's voxels at once (one numpy pass per probe step, a few steps). A
  scan's lookups and new voxels cost O(its voxels), whatever the map's size; the table
  doubles (rehash of its keys) when it would pass half full.
- tile index (for :meth:`local_map`): the slots of each 2D tile of ``2**_tile_bits``
  voxels (about 16 m) in x and y, ascending, in ``_tiles`` (dict: packed tile -> list of
  slot chunks, merged when read or every few appends); the slots created since the last
  query are entered by the next one, so inserts do no tile work.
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
# key index: an empty hash-table entry, the largest load, the hash's constant
_EMPTY = -1
_MAX_LOAD = 0.5
_FIB = np.uint64(0x9E3779B97F4A7C15)  # 2**64 / golden ratio
_W = 8  # probe window after the home entry; _hkeys repeats its first _W entries at its end
_TILE_M = 16.0  # local_map's tile edge (rounded to a power of two of voxels)
_TILE_CHUNKS = 16  # a tile's slot chunks are merged into one when there are this many
_TILE_VSORT = 1 << _BITS  # up to this many new slots, tiles are grouped by a value sort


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


def _tile_key(tx: int | np.ndarray, ty: int | np.ndarray) -> int | np.ndarray:
    """One key of 2D tile indices (ints or int64 arrays): x in the high bits, as
    :func:`_pack` orders voxels."""
    return ((tx + _HALF) << _BITS) | (ty + _HALF)


def _tile_xy(key: int) -> tuple[int, int]:
    """Inverse of :func:`_tile_key` for one key."""
    return (key >> _BITS) - _HALF, (key & _MASK) - _HALF


def _unpack(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_pack`."""
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK],
                    axis=1) - _HALF


def _hash(keys: np.ndarray, bits: int) -> np.ndarray:
    """Hash-table positions (int64 in ``[0, 2**bits)``) of int64 keys: Fibonacci hashing,
    the top ``bits`` of ``key * 2**64 / golden ratio`` (mod 2**64). Every key bit reaches
    the top bits, and keys in arithmetic progression (a wall's voxels, a ground row) land
    evenly spread, so home entries collide like random ones (measured on recorded maps)."""
    h = keys.astype(np.uint64)
    h *= _FIB
    h >>= np.uint64(64 - bits)
    return h.view(np.int64)


class VoxelHashMap:
    """A voxel hash map of 3D points with a bounded number of points per voxel."""

    def __init__(self, config: VoxelMapConfig | None = None) -> None:
        self.config = config or VoxelMapConfig()
        self._vs = float(self.config.voxel_size_m)
        self._K = int(self.config.max_points_per_voxel)
        self.origin: np.ndarray | None = None
        self._new_table(11)
        # tile edge in voxels 2**_tile_bits, the power of two nearest _TILE_M
        self._tile_bits = int(min(max(round(np.log2(_TILE_M / self._vs)), 0), _BITS - 1))
        self._tiles: dict[int, list[np.ndarray]] = {}
        self._n_tiled = 0  # slots [0, _n_tiled) are in _tiles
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

    # ------------------------------------------------------------------ key index
    def _new_table(self, bits: int) -> None:
        """An empty hash table of ``2**bits`` entries: ``_hkeys`` (key or ``_EMPTY``;
        entries ``[size, size + _W)`` repeat ``[0, _W)`` so that every probe window is one
        contiguous run) and ``_hslots`` (the key's slot)."""
        self._hbits = bits
        self._hkeys = np.full((1 << bits) + _W, _EMPTY, np.int64)
        self._hslots = np.zeros(1 << bits, np.int64)

    def _probe(self, keys: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear probing for all ``keys`` at once from the table positions ``pos``
        (overwritten): per key the first entry holding it or empty, and whether it holds it.

        The first step reads one entry per key (most stop there: the table is at most half
        full); the keys left read the next ``_W`` entries at a time (one row of a strided
        view: window ``s`` is entries ``s .. s + _W - 1``)."""
        tk = self._hkeys
        mask = (1 << self._hbits) - 1
        t = np.take(tk, pos)
        hit = t == keys
        go = np.flatnonzero(~hit & (t != _EMPTY))
        if len(go):
            win = np.lib.stride_tricks.as_strided(
                tk, (len(tk) - _W + 1, _W), (tk.strides[0], tk.strides[0]), writeable=False)
        while len(go):
            start = pos[go] + 1
            start &= mask
            rows = win[start]  # (m, _W): the entries start .. start + _W - 1
            kh = rows == keys[go][:, None]
            stop = rows == _EMPTY
            stop |= kh
            first = stop.argmax(axis=1)
            # a row has a stop / the key when any of its _W bools is set: one uint64 each
            done = stop.view(np.uint64).reshape(-1) != 0
            first[~done] = _W - 1  # none in the window: go on after it
            start += first
            start &= mask
            pos[go] = start
            hit[go] = kh.view(np.uint64).reshape(-1) != 0
            go = go[~done]
        return pos, hit

    def _find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(slot, pos)`` of int64 keys: the slot, -1 where the key is not in the map,
        and its table entry (where absent: the empty entry it would take)."""
        pos, hit = self._probe(keys, _hash(keys, self._hbits))
        return np.where(hit, np.take(self._hslots, pos), -1), pos

    def _put(self, keys: np.ndarray, slots: np.ndarray, pos: np.ndarray) -> None:
        """Enter unique keys, none in the table, with their slots at ``pos`` (each key's
        first empty entry, from :meth:`_probe`). Of keys sharing an entry one wins (read
        back); the others probe on from the next entry, and so on."""
        tk, ts = self._hkeys, self._hslots
        size = 1 << self._hbits
        while True:
            tk[pos] = keys
            won = tk[pos] == keys
            ts[pos[won]] = slots[won]
            low = pos[won] < _W
            if low.any():  # the repeated head of the table
                tk[size + pos[won][low]] = keys[won][low]
            if won.all():
                return
            lost = ~won
            keys, slots = keys[lost], slots[lost]
            pos, _ = self._probe(keys, (pos[lost] + 1) & (size - 1))

    def _reserve(self, n_more: int) -> None:
        """Make room in the hash table for ``n_more`` new keys: double it (refilled with
        its keys) until the map's voxels and those fit at most half full."""
        bits = self._hbits
        if self._n_slots + n_more <= _MAX_LOAD * (1 << bits):
            return
        while self._n_slots + n_more > _MAX_LOAD * (1 << bits):
            bits += 1
        occ = np.flatnonzero(self._hkeys[: 1 << self._hbits] != _EMPTY)
        keys, slots = self._hkeys[occ], self._hslots[occ]
        self._new_table(bits)
        self._put(keys, slots, self._probe(keys, _hash(keys, bits))[0])

    # ------------------------------------------------------------------ tile index
    def _index_tiles(self) -> None:
        """Enter the slots created since the last call into their tiles (``local_map``
        calls this: inserts do no tile work). A slot's x, y voxel index comes from its
        centre (exact to far below a voxel; the query pads by a voxel anyway)."""
        s0, n = self._n_tiled, self._n_slots
        if s0 == n:
            return
        self._n_tiled = n
        b, inv = self._tile_bits, 1.0 / self._vs
        t = [np.floor((self._centre[s0:n, c] - self.origin[c]) * inv).astype(np.int64) >> b
             for c in range(2)]  # (per column: 1-D passes)
        tile = _tile_key(t[0], t[1])
        m = n - s0
        if m < _TILE_VSORT:  # one value sort of tile | index (unique values)
            v = tile << _BITS
            v |= np.arange(m)
            v.sort()
            tile = v >> _BITS
            sl = (v & _MASK) + s0  # ascending slots within a tile
        else:
            order = np.argsort(tile, kind="stable")
            tile = tile[order]
            sl = order + s0
        cut = np.flatnonzero(tile[1:] != tile[:-1]) + 1
        starts = [0, *cut.tolist()]
        ends = [*cut.tolist(), len(tile)]
        tiles = self._tiles
        for a, e, t in zip(starts, ends, tile[starts].tolist()):
            chunks = tiles.get(t)
            if chunks is None:
                tiles[t] = [sl[a:e]]
            else:
                chunks.append(sl[a:e])
                if len(chunks) >= _TILE_CHUNKS:
                    tiles[t] = [np.concatenate(chunks)]

    def _tile_slots(self, t: int) -> np.ndarray | None:
        """The slots of tile ``t`` (ascending; its chunks merged), None if it has none."""
        chunks = self._tiles.get(t)
        if chunks is None:
            return None
        if len(chunks) > 1:
            chunks[:] = [np.concatenate(chunks)]
        return chunks[0]

    def _slots_near(self, centre: np.ndarray, radius_m: float) -> np.ndarray:
        """The slots (ascending) of every voxel whose index is within ``|radius_m|``
        (+ 1 voxel) of ``centre`` in x and y: those of the tiles overlapping that square
        (a superset: the caller tests the distance)."""
        if not np.isfinite(centre[:2]).all():
            return np.empty(0, np.int64)
        self._index_tiles()
        r = abs(float(radius_m))
        b = self._tile_bits
        rng = []
        for c in range(2):
            lo, hi = np.floor((centre[c] + np.array([-r, r]) - self.origin[c]) / self._vs)
            lo, hi = np.clip([lo - 1, hi + 1], -_HALF, _HALF - 1).astype(np.int64).tolist()
            rng.append((lo >> b, hi >> b))
        (x0, x1), (y0, y1) = rng
        found = []
        if (x1 - x0 + 1) * (y1 - y0 + 1) <= len(self._tiles):
            for tx in range(x0, x1 + 1):
                for ty in range(y0, y1 + 1):
                    s = self._tile_slots(_tile_key(tx, ty))
                    if s is not None:
                        found.append(s)
        else:  # a square larger than the mapped tiles: test each tile
            for t in list(self._tiles):
                tx, ty = _tile_xy(t)
                if x0 <= tx <= x1 and y0 <= ty <= y1:
                    found.append(self._tile_slots(t))
        if not found:
            return np.empty(0, np.int64)
        return np.sort(np.concatenate(found), kind="stable") if len(found) > 1 else found[0]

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
        """Bytes held by the used part of the storage (what grows with mapped area): per
        voxel its storage row and its key and slot (16 bytes; not counted: the hash
        table's free entries, up to 3x that, and the tile index's 8 bytes)."""
        n = self._n_slots
        per_slot = (self._points.itemsize * 3 * self._K + 4 + 4 * self._K + self._K + 24)
        return int(n * per_slot + 16 * n)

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
        self._reserve(len(ukeys))  # (before the lookup: its empty entries stay valid)
        slot, hpos = self._find(ukeys)
        new = slot < 0
        n_new = int(np.count_nonzero(new))
        if n_new:
            if self._n_slots + n_new > len(self._count):
                self._alloc(max(2 * len(self._count), self._n_slots + n_new))
            new_slots = np.arange(self._n_slots, self._n_slots + n_new)
            slot[new] = new_slots
            self._centre[new_slots] = (uijk[new] + 0.5) * self._vs + self.origin
            self._count[new_slots] = 0
            self._n_slots += n_new
            self._put(ukeys[new], new_slots, hpos[new])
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
            # the voxels of the tiles around the centre (so the query does not grow with
            # the map), ascending by slot
            cand = self._slots_near(centre, radius_m)
        else:
            cand = np.arange(self._n_slots)
        dc = np.take(self._centre, cand, axis=0)
        dc -= centre
        d2 = np.einsum("ij,ij->i", dc, dc)
        keep = (d2 <= radius_m * radius_m) & (self._count[cand] > 0)
        if radius_m < 0:
            # a negative radius (meaningless, but kept as before): the x-index range
            # [floor(x - r) - 1, floor(x + r) + 1] the sorted-key versions searched
            ix = np.floor((self._centre[cand, 0] - self.origin[0]) / self._vs)
            o = self.origin[0]
            keep &= ((ix >= np.floor((centre[0] - radius_m - o) / self._vs) - 1)
                     & (ix <= np.floor((centre[0] + radius_m - o) / self._vs) + 1))
        slots = cand[keep]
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
        if self.origin is None or len(points) == 0 or self._n_slots == 0:
            return 0
        hit = self._find(np.unique(self.voxel_keys(points)))[0]
        hit = hit[hit >= 0]
        mask = np.zeros((self._n_slots, self._K), bool)
        mask[hit] = True
        return self._remove_mask(mask)
