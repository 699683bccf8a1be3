"""Voxel hash map: bounded per voxel, memory bounded by area, queries and removal."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_registration.voxel_map import VoxelHashMap, VoxelMapConfig


def _ring_scan(rng, centre, n=3000):
    """Points on a ground disc and a circular wall (radius 30 m) seen from ``centre``."""
    ang = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(2, 25, n)
    ground = np.c_[centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang), np.zeros(n)]
    ang2 = rng.uniform(0, 2 * np.pi, n)
    wall = np.c_[30 * np.cos(ang2), 30 * np.sin(ang2), rng.uniform(0, 5, n)]
    return np.r_[ground, wall]


def test_at_most_k_points_per_voxel_and_counts_match():
    rng = np.random.default_rng(1)
    cfg = VoxelMapConfig(voxel_size_m=1.0, max_points_per_voxel=5)
    vmap = VoxelHashMap(cfg)
    pts = rng.uniform(0, 3, size=(2000, 3))  # 27 voxels, ~74 points each
    stored = vmap.insert(pts)
    assert stored == 27 * 5
    out = vmap.points()
    assert len(out) == vmap.n_points == 27 * 5
    ijk = np.floor(out).astype(int)
    _, counts = np.unique(ijk, axis=0, return_counts=True)
    assert counts.max() == 5 and len(counts) == 27
    # every stored point is one of the inserted points
    assert np.isin(out.view([("", float)] * 3), pts.view([("", float)] * 3)).all()


def test_nan_and_dynamic_points_are_not_stored():
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=0.5, max_points_per_voxel=4))
    pts = np.array([[0.1, 0.1, 0.1], [np.nan, 0, 0], [5.1, 5.1, 5.1]])
    assert vmap.insert(pts, dynamic=np.array([False, False, True])) == 1
    np.testing.assert_allclose(vmap.points(), [[0.1, 0.1, 0.1]])


def test_memory_bounded_when_driving_in_circles():
    rng = np.random.default_rng(2)
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=0.5, max_points_per_voxel=4))
    sizes = []
    for lap in range(6):
        for k in range(12):
            a = 2 * np.pi * k / 12
            vmap.insert(_ring_scan(rng, (10 * np.cos(a), 10 * np.sin(a))), tag=lap)
        sizes.append((vmap.nbytes, vmap.n_points, vmap.n_voxels))
    # the first lap maps the area; later laps (same area) add less and less: the voxels
    # saturate, the voxel count converges, and the points never exceed K x voxels
    growth = [sizes[i + 1][1] - sizes[i][1] for i in range(len(sizes) - 1)]
    assert growth[-1] < 0.15 * sizes[0][1]
    assert growth[-1] <= growth[0]
    assert sizes[-1][1] <= 4 * sizes[-1][2]
    # the area: a ground disc of radius 35 m + a wall of radius 30 m, 5 m high (at most
    # 2 voxels thick): the voxel count is bounded by the area, whatever the laps
    area_bound = np.pi * 35**2 / 0.25 + (2 * np.pi * 30 / 0.5) * (5 / 0.5) * 2
    assert sizes[-1][2] < area_bound


def test_local_map_returns_only_voxels_in_radius():
    rng = np.random.default_rng(3)
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=1.0, max_points_per_voxel=3))
    pts = rng.uniform(-50, 50, size=(20000, 3))
    vmap.insert(pts)
    local = vmap.local_map(np.array([10.0, -5.0, 0.0]), 15.0)
    d = np.linalg.norm(local - [10, -5, 0], axis=1)
    assert len(local) > 0 and d.max() <= 15.0 + np.sqrt(3) * 0.5 + 1e-9
    allp = vmap.points()
    d_all = np.linalg.norm(allp - [10, -5, 0], axis=1)
    # everything clearly inside the radius is returned
    assert np.count_nonzero(d_all < 15.0 - 1.0) <= len(local)
    one = vmap.local_map(np.array([10.0, -5.0, 0.0]), 15.0, max_per_voxel=1)
    assert len(one) < len(local)


def test_remove_tagged_dynamic_and_near():
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=1.0, max_points_per_voxel=4,
                                       drop_dynamic=False))
    a = np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [3.5, 0.5, 0.5]])
    b = np.array([[0.7, 0.5, 0.5], [10.5, 0.5, 0.5]])
    vmap.insert(a, tag=1)
    vmap.insert(b, tag=2, dynamic=np.array([False, True]))
    assert vmap.n_points == 5
    assert vmap.remove_dynamic() == 1
    assert vmap.remove_tagged([1]) == 3
    np.testing.assert_allclose(vmap.points(), [[0.7, 0.5, 0.5]])
    # a later insert refills the emptied voxel
    vmap.insert(np.array([[0.2, 0.2, 0.2]]), tag=3)
    assert vmap.n_points == 2
    assert vmap.remove_near(np.array([[0.9, 0.9, 0.9]])) == 2
    assert vmap.n_points == 0


def test_running_point_count_matches_the_storage():
    """n_points is a running total (asked for every scan): it must equal the stored
    points through inserts (also the finite fast path) and every kind of removal."""
    rng = np.random.default_rng(4)
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=0.5, max_points_per_voxel=3,
                                       drop_dynamic=False))
    for k in range(5):
        pts = rng.uniform(-5, 5, size=(800, 3))
        if k % 2:
            vmap.insert(pts, tag=k, finite=True)
        else:
            pts[::7] = np.nan
            vmap.insert(pts, tag=k, dynamic=rng.random(len(pts)) < 0.1)
        assert vmap.n_points == len(vmap.points())
    vmap.remove_tagged([1])
    assert vmap.n_points == len(vmap.points())
    vmap.remove_dynamic()
    vmap.remove_near(rng.uniform(-5, 5, size=(20, 3)))
    assert vmap.n_points == len(vmap.points()) > 0


def test_large_coordinates_keep_precision():
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=0.1, max_points_per_voxel=2))
    pts = np.array([[500000.123456, 5400000.654321, 312.0001]])
    vmap.insert(pts + [[0, 0, 0]])
    np.testing.assert_array_equal(vmap.points(), pts)


def test_config_validation():
    with pytest.raises(ValueError):
        VoxelMapConfig(voxel_size_m=0.0)
    with pytest.raises(ValueError):
        VoxelMapConfig(max_points_per_voxel=0)


def test_local_map_slab_query_equals_brute_force():
    """local_map searches only the x slab of keys around the centre: the same voxels as a
    distance test over every voxel, also near the slab edges and with negative indices."""
    rng = np.random.default_rng(4)
    vm = VoxelHashMap(VoxelMapConfig(voxel_size_m=0.5, max_points_per_voxel=3))
    pts = rng.uniform([-60, -30, -5], [60, 30, 5], (40000, 3))
    vm.insert(pts)
    centres = vm._centre[: vm._n_slots]
    for c, r in (([0.0, 0.0, 0.0], 10.0), ([-55.0, 20.0, 1.0], 7.3), ([59.9, -29.0, 0.0], 25.0),
                 ([200.0, 0.0, 0.0], 10.0), ([3.0, 1.0, 0.0], 0.26)):
        got = vm.local_map(c, r)
        d2 = ((centres - np.asarray(c)) ** 2).sum(axis=1)
        slots = np.flatnonzero(d2 <= r * r)
        want = vm._points[slots][vm._valid(slots)]
        assert np.array_equal(got, want), (c, r, len(got), len(want))
    assert len(vm.local_map([0.0, 0.0, 0.0], np.inf)) == vm.n_points


def _reference_insert(store: dict, points: np.ndarray, tag: int, dyn, vs: float, origin,
                      K: int, drop_dynamic: bool) -> int:
    """The insert rule point by point: a finite (kept) point goes into its voxel while the
    voxel holds fewer than K points, in scan order."""
    stored = 0
    for i, p in enumerate(points):
        if not np.isfinite(p).all() or (dyn is not None and drop_dynamic and dyn[i]):
            continue
        key = tuple(np.clip(np.floor((p - origin) / vs), -(1 << 20), (1 << 20) - 1)
                    .astype(np.int64))
        cell = store.setdefault(key, [])
        if len(cell) < K:
            cell.append((tuple(p), tag, bool(dyn[i]) if dyn is not None else False))
            stored += 1
    return stored


@pytest.mark.parametrize("span_m", [40.0, 3000.0])  # local packing / argsort fallback
def test_insert_equals_the_point_by_point_rule(span_m):
    """insert() expands only the points each voxel still has room for (a full voxel takes
    nothing): per voxel, the stored points, their order, tags and dynamic flags are those
    of the point-by-point rule, over several scans into partly filled voxels."""
    rng = np.random.default_rng(7)
    K, vs = 4, 0.5
    vmap = VoxelHashMap(VoxelMapConfig(voxel_size_m=vs, max_points_per_voxel=K,
                                       drop_dynamic=False))
    ref: dict = {}
    for k in range(6):
        n = 3000
        pts = rng.uniform(-4, 4, (n, 3))  # dense: voxels fill up over the scans
        far = rng.random(n) < 0.1
        pts[far] = rng.uniform(-span_m / 2, span_m / 2, (int(far.sum()), 3))
        dyn = None
        if k % 2:
            pts[::11] = np.nan
            dyn = rng.random(n) < 0.2
        got = vmap.insert(pts, tag=k, dynamic=dyn, finite=dyn is None)
        assert got == _reference_insert(ref, pts, k, dyn, vs, vmap.origin, K, False)
    n = vmap._n_slots
    ijk = np.floor((vmap._centre[:n] - vmap.origin) / vs).astype(np.int64)
    assert vmap.n_points == sum(len(c) for c in ref.values())
    assert vmap.n_voxels == len(ref)
    for s in range(n):
        cell = ref[tuple(ijk[s])]
        c = vmap._count[s]
        assert c == len(cell)
        assert np.array_equal(vmap._points[s, :c], np.array([p for p, _, _ in cell]))
        assert list(vmap._tag[s, :c]) == [t for _, t, _ in cell]
        assert list(vmap._dynamic[s, :c]) == [d for _, _, d in cell]
    # the key index finds every voxel, and no other key
    assert np.array_equal(vmap._find(vmap.voxel_keys(vmap._centre[:n]))[0], np.arange(n))
    assert (vmap._find(vmap.voxel_keys(vmap._centre[:n] + [0.0, 0.0, 1e3]))[0] == -1).all()


class SortedKeyVoxelMap(VoxelHashMap):
    """Reference: the key index of the versions before the hash table, a sorted key array
    with a parallel slot array (lookups by ``searchsorted``, new voxels by one masked copy:
    O(map size) per scan), and ``local_map``'s candidates the x slab of the sorted keys.
    The rest (grouping, storage, queries) is the class under test's. Also used by
    bench/bench_voxel_map.py as the "before"."""

    def __init__(self, config: VoxelMapConfig | None = None) -> None:
        super().__init__(config)
        self._keys = np.empty(0, np.int64)
        self._slot_of = np.empty(0, np.int64)

    def _reserve(self, n_more: int) -> None:
        pass

    def _find(self, keys):
        pos = np.searchsorted(self._keys, keys)
        found = np.zeros(len(keys), bool)
        inb = pos < len(self._keys)
        found[inb] = self._keys[pos[inb]] == keys[inb]
        slot = np.full(len(keys), -1, np.int64)
        slot[found] = self._slot_of[pos[found]]
        return slot, pos

    def _put(self, keys, slots, pos):
        # np.insert(keys, pos, new) for ascending pos, as one masked copy
        k = len(pos)
        at = pos + np.arange(k)
        old = np.ones(len(self._keys) + k, bool)
        old[at] = False
        out_k = np.empty(len(self._keys) + k, np.int64)
        out_k[at] = keys
        out_k[old] = self._keys
        out_s = np.empty(len(self._keys) + k, np.int64)
        out_s[at] = slots
        out_s[old] = self._slot_of
        self._keys, self._slot_of = out_k, out_s

    def _slots_near(self, centre, radius_m):
        half, bits = 1 << 20, 21
        i_lo, i_hi = np.floor((centre[0] + np.array([-radius_m, radius_m])
                               - self.origin[0]) / self._vs).astype(np.int64)
        i_lo, i_hi = max(int(i_lo) - 1, -half), min(int(i_hi) + 1, half - 1)
        k_lo = (i_lo + half) << (2 * bits)
        k_hi = ((i_hi + half) << (2 * bits)) | ((1 << (2 * bits)) - 1)
        a = int(np.searchsorted(self._keys, k_lo, side="left"))
        b = int(np.searchsorted(self._keys, k_hi, side="right"))
        return np.sort(self._slot_of[a:b])


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _assert_same_maps(a: VoxelHashMap, b: VoxelHashMap) -> None:
    assert (a.n_points, a.n_voxels, a.nbytes) == (b.n_points, b.n_voxels, b.nbytes)
    assert _same(a.points(), b.points())
    assert _same(a.voxel_centres(), b.voxel_centres())
    for x, y in zip(a.points_with_tags(), b.points_with_tags()):
        assert _same(x, y)
    n = a._n_slots
    assert _same(a._dynamic[:n], b._dynamic[:n])


def test_hash_index_equals_the_sorted_key_index():
    """Side by side with the sorted-key reference on the same calls, byte for byte: a
    vehicle driving a loop (out along y, back along x and y onto its start, so voxels are
    revisited after many scans), NaN rows, dynamic flags (stored and dropped), removals by
    tag, flag and voxel, and local maps of many radii (also zero, negative, huge and
    infinite) and per-voxel caps, through the hash table's doublings and the tiles'
    chunk merges."""
    rng = np.random.default_rng(11)
    for drop in (False, True):
        cfg = VoxelMapConfig(voxel_size_m=0.5, max_points_per_voxel=3, drop_dynamic=drop)
        new, ref = VoxelHashMap(cfg), SortedKeyVoxelMap(cfg)
        # a square loop of 48 scans, 25 m a side, then half of it again
        corners = np.array([[0.0, 0.0], [0.0, 25.0], [25.0, 25.0], [25.0, 0.0], [0.0, 0.0]])
        path = np.concatenate([np.linspace(corners[i], corners[i + 1], 12, endpoint=False)
                               for i in range(4)])
        path = np.r_[path, path[:24]]
        for k, (x, y) in enumerate(path):
            n = 1500
            pts = np.c_[x + rng.normal(0, 8, n), y + rng.normal(0, 8, n),
                        rng.uniform(-1, 4, n)]
            pts[rng.random(n) < 0.05] = np.nan
            dyn = rng.random(n) < 0.1 if k % 3 else None
            fin = dyn is None and k % 2 == 0
            if fin:
                pts = pts[np.isfinite(pts).all(axis=1)]
            assert new.insert(pts, tag=k, dynamic=dyn, finite=fin) == \
                ref.insert(pts, tag=k, dynamic=dyn, finite=fin)
            if k % 5 == 0:
                c = np.r_[x, y, 0.0] + rng.normal(0, 3, 3)
                for r, m in ((12.0, 2), (0.0, None), (0.3, 1), (-0.4, None), (3.7, 3),
                             (40.0, None), (1e12, 2), (np.inf, None)):
                    assert _same(new.local_map(c, r, m), ref.local_map(c, r, m)), (k, r, m)
            if k == 30:
                assert new.remove_tagged([3, 4, 17]) == ref.remove_tagged([3, 4, 17])
            if k == 40:
                assert new.remove_dynamic() == ref.remove_dynamic()
                q = rng.uniform(-10, 35, (200, 3))
                assert new.remove_near(q) == ref.remove_near(q)
            _assert_same_maps(new, ref)
        assert new._hbits > 11  # the table grew (rehashed) on the way
        assert len(new._tiles) > 4
    # a non-finite centre: no voxel (the reference's slab search cannot take it)
    assert len(new.local_map([np.nan, 0.0, 0.0], 10.0)) == 0
    assert len(new.local_map([0.0, 0.0, np.nan], 10.0)) == 0


def test_hash_table_probing_and_growth():
    """Keys colliding in the hash table (many sharing a home entry, clusters longer than
    the probe windows, wrapping past the table's end) are all found, and keys not in the
    table are not; the table stays at most half full."""
    import lidar_registration.voxel_map as vmod

    vm = VoxelHashMap(VoxelMapConfig())
    rng = np.random.default_rng(5)
    keys = np.unique(rng.integers(0, 1 << 62, 5000))
    for part in np.array_split(keys, 7):
        vm._reserve(len(part))
        slot, pos = vm._find(part)
        assert (slot == -1).all()
        vm._put(part, np.arange(vm._n_slots, vm._n_slots + len(part)), pos)
        vm._n_slots += len(part)
    assert np.array_equal(vm._find(keys)[0], np.arange(len(keys)))
    assert vm._n_slots <= vmod._MAX_LOAD * (1 << vm._hbits)
    others = np.setdiff1d(rng.integers(0, 1 << 62, 3000), keys)
    assert (vm._find(others)[0] == -1).all()
    # a dense cluster: 300 keys with the same home entry near the table's end (longer
    # than many probe windows, wrapping to the table's start)
    vm2 = VoxelHashMap(VoxelMapConfig())
    vm2._new_table(12)
    cand = np.arange(1, 4_000_000, dtype=np.int64)
    same = cand[vmod._hash(cand, 12) == 4093][:300]
    assert len(same) == 300
    slot, pos = vm2._find(same)
    assert (slot == -1).all()
    vm2._put(same, np.arange(300), pos)
    assert np.array_equal(vm2._find(same)[0], np.arange(300))
    assert (vm2._hkeys[:300 - 3] != -1).all()  # the cluster wrapped to the table's start
    assert np.array_equal(vm2._hkeys[4096:], vm2._hkeys[:8])  # (its repeated head)
    assert (vm2._find(cand[:2000][~np.isin(cand[:2000], same)])[0] == -1).all()



def test_tile_grouping_by_argsort_equals_the_value_sort(monkeypatch):
    """local_map's tiles take the new slots by a value sort of tile | index, or by a stable
    argsort when there are too many for the index bits: the same local maps either way."""
    import lidar_registration.voxel_map as vmod

    rng = np.random.default_rng(12)
    pts = [rng.uniform([-80, -80, -2], [80, 80, 5], (4000, 3)) for _ in range(4)]
    out = []
    for limit in (vmod._TILE_VSORT, 0):
        monkeypatch.setattr(vmod, "_TILE_VSORT", limit)
        vm = VoxelHashMap(VoxelMapConfig(voxel_size_m=0.5))
        got = []
        for k, p in enumerate(pts):
            vm.insert(p, tag=k)
            got.append(vm.local_map([10.0 * k, -5.0, 0.0], 30.0, max_per_voxel=2))
        out.append(got)
    assert all(_same(a, b) for a, b in zip(*out))
    assert len(out[0][-1]) > 100
