"""PointCloud2 helpers: the fast paths equal the plain numpy definitions."""

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.msgs import pointcloud2 as pc2

PADDED = np.dtype({"names": ["x", "y", "z", "intensity", "t"],
                   "formats": ["<f4", "<f4", "<f4", "u1", "<u4"],
                   "offsets": [0, 4, 8, 12, 16], "itemsize": 24})


def _cloud(n=300, dtype=PADDED, height=1):
    rng = np.random.default_rng(0)
    arr = np.zeros(n, dtype)
    for name in dtype.names:
        arr[name] = rng.uniform(0, 100, n).astype(dtype.fields[name][0])
    return arr, pc2.create_cloud_from_array(msgs.make_header(10**18, "lidar"),
                                            arr.reshape(height, -1))


def test_copy_points_equals_a_numpy_copy():
    arr, cloud = _cloud(height=3)
    view = pc2.read_points(cloud, reshape_organized_cloud=True)
    for src in (view, view.reshape(-1), view[:, ::2], view[:0]):
        out = pc2.copy_points(src)
        assert out.dtype == src.dtype and out.shape == src.shape and out.flags.c_contiguous
        assert np.array_equal(out, src) and not np.shares_memory(out, src)
    plain = np.arange(10.0)
    assert np.array_equal(pc2.copy_points(plain), plain)


def test_read_points_with_a_validated_dtype():
    arr, cloud = _cloud()
    dtype = pc2.validate_cloud(cloud)
    assert np.array_equal(pc2.read_points(cloud, dtype=dtype), pc2.read_points(cloud))


@pytest.mark.parametrize("m", [0, 1, 2, 3, 4, 7, 8, 100, 101])
def test_median_threshold_decision_equals_np_median(m):
    rng = np.random.default_rng(m)
    for _ in range(200):
        # values around the threshold, many exactly on it, both signs
        v = rng.choice([-2.0, -1.0, 0.0, 0.5, 1.0, 1.5, 3.0], size=m)
        ref = bool(m) and float(np.median(np.abs(v))) > 1.0
        assert pc2._median_abs_above(v, 1.0) == ref


def test_time_field_conventions_unchanged():
    hdr = 1_700_000_000_000_000_000
    rel = np.linspace(0, 0.1, 11).astype(np.float32)
    st, valid, conv = pc2._time_from_field(rel, "time", hdr)
    assert conv == "relative" and valid.all()
    assert np.array_equal(st, hdr + np.round(rel.astype(float) * 1e9).astype(np.int64))
    rel_nan = rel.copy()
    rel_nan[3] = np.nan
    st2, valid2, _ = pc2._time_from_field(rel_nan, "time", hdr)
    assert not valid2[3] and np.array_equal(st2[valid2], st[valid2]) and st2[3] == hdr
    secs = 1.7e9 + rel.astype(float)
    assert pc2._time_from_field(secs, "timestamp", hdr)[2] == "absolute"
    assert pc2._time_from_field(secs * 1e9, "timestamp", hdr)[2] == "absolute"


def test_is_dense_fast_check_equals_the_mask():
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    arr = np.zeros(20, dt)
    assert pc2._all_finite_xyz(arr)
    big = arr.copy()
    big["x"], big["y"] = 3e38, 3e38            # finite, but x + y overflows float32
    with np.errstate(over="ignore"):
        assert pc2._all_finite_xyz(big)
    for bad in (np.nan, np.inf, -np.inf):
        b = arr.copy()
        b["z"][5] = bad
        assert not pc2._all_finite_xyz(b)
        cloud = pc2.create_cloud_from_array(msgs.make_header(1, "l"), b)
        assert cloud.is_dense is False
    assert pc2.create_cloud_from_array(msgs.make_header(1, "l"), arr).is_dense is True
