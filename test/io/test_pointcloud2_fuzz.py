"""Hypothesis fuzzing of the PointCloud2 decoder: a correctly shaped array or a CloudError,
never another exception, never a hang."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidar_registration import msgs
from lidar_registration.msgs import pointcloud2 as pc

SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
FUZZ = settings(max_examples=250, deadline=500, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

names = st.sampled_from(["x", "y", "z", "intensity", "ring", "t", "time", "rgb", "", "é"])
fields_st = st.lists(
    st.builds(lambda n, o, d, c: msgs.PointField(name=n, offset=o, datatype=d, count=c),
              names, st.integers(0, 40), st.integers(0, 10), st.integers(0, 4)),
    min_size=0, max_size=7)


@st.composite
def clouds(draw):
    fields = draw(fields_st)
    point_step = draw(st.integers(0, 48))
    width = draw(st.one_of(st.integers(0, 12), st.sampled_from([2**31, 2**32 - 1])))
    height = draw(st.one_of(st.integers(0, 3), st.sampled_from([2**31, 2**32 - 1])))
    row_step = draw(st.one_of(st.just(width * point_step),
                              st.integers(0, 64),
                              st.just(width * point_step + draw(st.integers(0, 7)))))
    exact = min(row_step * height, 4096)
    n_data = draw(st.one_of(st.just(exact), st.integers(0, 600)))
    data = draw(st.binary(min_size=n_data, max_size=n_data))
    return msgs.PointCloud2(
        header=msgs.make_header(draw(st.integers(0, 2**62)), "f"), height=height, width=width,
        fields=fields, is_bigendian=draw(st.booleans()), point_step=point_step,
        row_step=row_step, data=np.frombuffer(data, dtype=np.uint8), is_dense=True)


@st.composite
def valid_clouds(draw):
    """Well-formed random layouts: fields laid out without overlap, random bytes."""
    n_fields = draw(st.integers(1, 6))
    fields, offset = [], 0
    for i in range(n_fields):
        offset += draw(st.integers(0, 3))
        datatype = draw(st.integers(1, 8))
        count = draw(st.integers(1, 3))
        fields.append(msgs.PointField(name=f"f{i}", offset=offset, datatype=datatype,
                                      count=count))
        offset += SIZE[datatype] * count
    point_step = offset + draw(st.integers(0, 5))
    width, height = draw(st.integers(0, 9)), draw(st.integers(1, 3))
    row_step = width * point_step + draw(st.integers(0, 6))
    data = draw(st.binary(min_size=row_step * height, max_size=row_step * height))
    cloud = msgs.PointCloud2(
        header=msgs.make_header(0, "f"), height=height, width=width, fields=fields,
        is_bigendian=draw(st.booleans()), point_step=point_step, row_step=row_step,
        data=np.frombuffer(data, dtype=np.uint8), is_dense=False)
    return cloud


def _decode(cloud) -> None:
    try:
        dtype = pc.validate_cloud(cloud, require_xyz=False, max_points=10_000)
    except pc.CloudError as exc:
        assert exc.reason and exc.reason.replace("_", "").isalpha()
        return
    arr = pc.read_points(cloud, max_points=10_000)
    assert arr.shape == (int(cloud.width) * int(cloud.height),)
    assert arr.dtype == dtype and arr.dtype.itemsize == max(cloud.point_step, 0) or \
        cloud.width * cloud.height == 0
    table = pc.read_points_numpy(cloud)
    assert table.shape[0] == len(arr)
    try:
        xyz, mask = pc.read_xyz(cloud, max_points=10_000)
    except pc.CloudError as exc:
        assert exc.reason in ("no_xyz", "xyz_not_float")
    else:
        assert xyz.shape == (int(mask.sum()), 3) and mask.shape == (len(arr),)
    times = pc.point_stamps_ns(cloud, arr)
    assert times.stamps_ns is None or times.stamps_ns.shape == (len(arr),)


@FUZZ
@given(clouds())
def test_arbitrary_clouds_decode_or_raise_clouderror(cloud):
    _decode(cloud)


@FUZZ
@given(valid_clouds())
def test_well_formed_random_layouts_decode_to_the_right_bytes(cloud):
    arr = pc.read_points(cloud, reshape_organized_cloud=True)
    assert arr.shape == (cloud.height, cloud.width)
    raw = bytes(cloud.data)
    # every field of every point equals the bytes at row*row_step + col*point_step + offset
    for f in cloud.fields:
        order = ">" if cloud.is_bigendian else "<"
        base = np.dtype(pc._DATATYPES[f.datatype]).newbyteorder(order)
        for r in range(cloud.height):
            for c in range(cloud.width):
                start = r * cloud.row_step + c * cloud.point_step + f.offset
                want = np.frombuffer(raw, dtype=base, count=f.count, offset=start)
                got = arr[f.name][r:r + 1, c]  # an array keeps the byte order
                assert got.tobytes() == want.tobytes()
    _decode(cloud)
