"""obstacle_output's cloud readers and writers: the fast paths equal the generic ones."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.msgs.pointcloud2 import (
    FLOAT32,
    FLOAT64,
    UINT8,
    UINT16,
    create_cloud_from_array,
    read_points,
    validate_cloud,
)
from lidar_registration.obstacle_output import cloud_column, cloud_xyz32, subset_cloud


def _generic_xyz(arr):
    """The node's former reader: one strided float32 copy per coordinate."""
    xyz = np.empty((arr.size, 3), dtype=np.float32)
    for k, name in enumerate("xyz"):
        xyz[:, k] = arr[name]
    return xyz


def _raw_cloud(fields, point_step, n, big=False, row_pad=0, height=1, seed=0):
    """A PointCloud2 with explicit PointFields over random bytes (padding and the other
    fields: any bit pattern) whose x, y, z are random values with NaNs, among them NaNs with
    a payload and a signalling NaN where the coordinates are float32."""
    rng = np.random.default_rng(seed)
    pf = [msgs.PointField(name=nm, offset=off, datatype=dt, count=1) for nm, off, dt in fields]
    width = n // height
    row_step = width * point_step + row_pad
    data = rng.integers(0, 256, row_step * height, dtype=np.uint8)
    cloud = msgs.PointCloud2(header=msgs.make_header(0, "lidar"), height=height, width=width,
                             fields=pf, is_bigendian=big, point_step=point_step,
                             row_step=row_step, data=data, is_dense=False)
    dtype = validate_cloud(cloud)
    view = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))
    for name in "xyz":
        ftype = dtype.fields[name][0]
        vals = rng.normal(0.0, 30.0, (height, width))
        vals.reshape(-1)[::17] = np.nan
        view[name] = vals.astype(ftype)
        if ftype.itemsize == 4:          # NaN payloads: a quiet one and a signalling one
            bits = view[name].view(ftype.str[0] + "u4")
            bits[0, 5] = 0x7FC00123
            bits[0, 9] = 0xFFA00001
    return cloud


LAYOUTS = {
    # the fused cloud's 23-byte layout
    "fused23": ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32),
                 ("intensity", 12, FLOAT32), ("ring", 16, UINT16), ("time", 18, FLOAT32),
                 ("age", 22, UINT8)], 23),
    # padding between and after fields, x, y, z not first
    "padded": ([("intensity", 0, FLOAT32), ("x", 8, FLOAT32), ("y", 12, FLOAT32),
                ("z", 16, FLOAT32), ("ring", 24, UINT16)], 32),
    # another order, gaps
    "shuffled": ([("z", 0, FLOAT32), ("ring", 4, UINT16), ("x", 7, FLOAT32),
                  ("y", 13, FLOAT32)], 19),
    # double precision coordinates
    "float64": ([("x", 0, FLOAT64), ("y", 8, FLOAT64), ("z", 16, FLOAT64),
                 ("age", 24, UINT8)], 25),
}


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("height,row_pad", [(1, 0), (4, 0), (4, 5)])
def test_cloud_xyz32_equals_the_per_field_copy(layout, big, height, row_pad):
    fields, step = LAYOUTS[layout]
    cloud = _raw_cloud(fields, step, 400, big=big, height=height, row_pad=row_pad)
    arr = read_points(cloud, dtype=validate_cloud(cloud)).reshape(-1)
    got = cloud_xyz32(arr)
    want = _generic_xyz(arr)
    assert got.dtype == np.float32 and got.shape == want.shape
    assert got.flags.f_contiguous          # one contiguous column per coordinate
    assert np.isnan(got).any()
    # bit for bit, NaN payloads included
    assert np.ascontiguousarray(got).view(np.uint32).tobytes() == want.view(np.uint32).tobytes()


def test_cloud_xyz32_of_an_empty_cloud():
    arr = np.zeros(0, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    assert cloud_xyz32(arr).shape == (0, 3)


def test_cloud_column_is_a_contiguous_copy():
    fields, step = LAYOUTS["fused23"]
    cloud = _raw_cloud(fields, step, 300, big=True)
    arr = read_points(cloud, dtype=validate_cloud(cloud)).reshape(-1)
    for name in ("ring", "age", "time"):
        col = cloud_column(arr, name)
        assert col.flags.c_contiguous and col.dtype == arr.dtype.fields[name][0]
        assert col.tobytes() == np.array(arr[name]).tobytes()


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("frac", [0.0, 0.3, 1.0])
def test_subset_cloud_rows_equal_the_structured_selection(layout, frac):
    fields, step = LAYOUTS[layout]
    cloud = _raw_cloud(fields, step, 500, seed=3)
    arr = read_points(cloud, dtype=validate_cloud(cloud)).reshape(-1)
    mask = np.random.default_rng(1).random(arr.size) < frac
    header = msgs.make_header(5, "lidar")
    got = subset_cloud(header, arr, mask, is_dense=False)
    want = create_cloud_from_array(header, np.ascontiguousarray(arr[mask]), is_dense=False)
    for attr in ("height", "width", "point_step", "row_step", "is_bigendian", "is_dense"):
        assert getattr(got, attr) == getattr(want, attr)
    assert [(f.name, f.offset, f.datatype, f.count) for f in got.fields] == \
        [(f.name, f.offset, f.datatype, f.count) for f in want.fields]
    out_g = read_points(got).reshape(-1)
    out_w = read_points(want).reshape(-1)
    for name in arr.dtype.names:        # every field's bytes (NaNs included)
        assert np.array(out_g[name]).tobytes() == np.array(out_w[name]).tobytes()
    # the padding bytes are the input's own (numpy's structured copy leaves them undefined)
    raw = np.asarray(cloud.data).reshape(-1, step)[mask]
    assert np.asarray(got.data).tobytes() == raw.tobytes()
    if layout == "fused23":             # no padding: the whole message is the same
        assert msgs.serialize(got) == msgs.serialize(want)


def test_subset_cloud_generic_path_for_row_padding_and_index_masks():
    fields, step = LAYOUTS["fused23"]
    cloud = _raw_cloud(fields, step, 400, height=4, row_pad=3)
    arr = read_points(cloud, dtype=validate_cloud(cloud)).reshape(-1)   # not contiguous
    mask = np.arange(arr.size) % 3 == 0
    header = msgs.make_header(5, "lidar")
    got = subset_cloud(header, arr, mask, is_dense=False)
    want = create_cloud_from_array(header, np.ascontiguousarray(arr[mask]), is_dense=False)
    assert msgs.serialize(got) == msgs.serialize(want)
    arr_c = read_points(_raw_cloud(fields, step, 100)).reshape(-1)
    idx = np.array([3, 1, 7])               # an index array: numpy's selection
    got = subset_cloud(header, arr_c, idx)
    assert np.array(read_points(got)["x"]).tobytes() == np.array(arr_c[idx]["x"]).tobytes()
