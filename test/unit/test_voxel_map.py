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
    # the sorted key index still finds every voxel
    assert np.array_equal(np.sort(vmap._keys), vmap._keys)
    assert np.array_equal(vmap._slot_of[np.searchsorted(vmap._keys, vmap.voxel_keys(
        vmap._centre[:n]))], np.arange(n))


def test_sorted_insert_equals_np_insert():
    """The key index takes new voxels by one masked copy: what ``np.insert`` gives, also
    with several new keys between the same two old ones and at both ends."""
    from lidar_registration.voxel_map import _insert_sorted

    rng = np.random.default_rng(8)
    keys = np.sort(rng.choice(10**6, 5000, replace=False)).astype(np.int64)
    slots = rng.permutation(5000).astype(np.int64)
    new = np.sort(np.setdiff1d(rng.integers(-10, 10**6 + 10, 700), keys))
    new = np.r_[-5, new, 10**7]  # both ends
    new = np.unique(new)
    pos = np.searchsorted(keys, new)
    new_slots = np.arange(5000, 5000 + len(new))
    got_k, got_s = _insert_sorted(keys, slots, pos, new, new_slots)
    assert np.array_equal(got_k, np.insert(keys, pos, new))
    assert np.array_equal(got_s, np.insert(slots, pos, new_slots))
    assert np.array_equal(got_k, np.sort(np.r_[keys, new]))
