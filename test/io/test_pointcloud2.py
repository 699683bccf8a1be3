"""PointCloud2 <-> numpy: the conversion matrix, time fields and malformed-cloud rejection.

Ground truth is built independently of the module under test: point bytes are packed
with :mod:`struct` and PointField datatype codes are the sensor_msgs constants.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.msgs import pointcloud2 as pc

# sensor_msgs/PointField constants (independent of the module under test)
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
STRUCT_CODE = {INT8: "b", UINT8: "B", INT16: "h", UINT16: "H", INT32: "i", UINT32: "I",
               FLOAT32: "f", FLOAT64: "d"}
SIZE = {INT8: 1, UINT8: 1, INT16: 2, UINT16: 2, INT32: 4, UINT32: 4, FLOAT32: 4, FLOAT64: 8}

HEADER_NS = 1_700_000_000_123_456_789


def field(name: str, offset: int, datatype: int, count: int = 1):
    return msgs.PointField(name=name, offset=offset, datatype=datatype, count=count)


def raw_cloud(fields, point_step: int, data: bytes, width: int, height: int = 1,
              row_step: int | None = None, bigendian: bool = False, dense: bool = True,
              stamp_ns: int = HEADER_NS):
    """A PointCloud2 around given bytes (no module code involved)."""
    return msgs.PointCloud2(
        header=msgs.make_header(stamp_ns, "lidar"), height=height, width=width,
        fields=list(fields), is_bigendian=bigendian, point_step=point_step,
        row_step=point_step * width if row_step is None else row_step,
        data=np.frombuffer(bytes(data), dtype=np.uint8).copy(), is_dense=dense)


def pack_points(fields, point_step: int, rows, order: str = "<") -> bytes:
    """Bytes of points laid out by ``fields`` (zero padding), packed with struct."""
    out = bytearray()
    for row in rows:
        buf = bytearray(point_step)
        for f, value in zip(fields, row):
            values = value if f.count > 1 else [value]
            fmt = order + STRUCT_CODE[f.datatype] * f.count
            struct.pack_into(fmt, buf, f.offset, *values)
        out += buf
    return bytes(out)


VELODYNE_FIELDS = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32),
                   field("intensity", 12, FLOAT32), field("ring", 16, UINT16),
                   field("time", 18, FLOAT32)]


def velodyne_rows(n: int, rng: np.random.Generator):
    rows = []
    for i in range(n):
        x, y, z = rng.uniform(-50, 50, 3)
        rows.append((float(x), float(y), float(z), float(rng.uniform(0, 255)), i % 16,
                     -0.1 + 0.1 * i / n))
    return rows


# -- the conversion matrix -------------------------------------------------------------------

def test_all_eight_datatypes_decode_like_struct():
    rng = np.random.default_rng(1)
    fields = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32)]
    offset = 12
    for code in range(1, 9):
        fields.append(field(f"f{code}", offset, code))
        offset += SIZE[code]
    point_step = offset
    limits = {INT8: (-128, 127), UINT8: (0, 255), INT16: (-32768, 32767), UINT16: (0, 65535),
              INT32: (-2**31, 2**31 - 1), UINT32: (0, 2**32 - 1)}
    rows = []
    for _ in range(20):
        row = [float(np.float32(v)) for v in rng.normal(size=3)]
        for code in range(1, 9):
            if code in limits:
                lo, hi = limits[code]
                row.append(int(rng.integers(lo, hi, endpoint=True)))
            else:
                row.append(float(np.float32(rng.normal() * 1e3)) if code == FLOAT32
                           else float(rng.normal() * 1e6))
        rows.append(row)
    rows[0][3:9] = [-128, 255, -32768, 65535, -2**31, 2**32 - 1]  # extremes of every int
    cloud = raw_cloud(fields, point_step, pack_points(fields, point_step, rows), len(rows))
    arr = pc.read_points(cloud)
    assert arr.dtype.itemsize == point_step
    for j, f in enumerate(fields):
        expected = np.array([r[j] for r in rows])
        assert arr[f.name].dtype.itemsize == SIZE[f.datatype]
        np.testing.assert_array_equal(arr[f.name].astype(np.float64),
                                      expected.astype(np.float64))
    # and they survive encode: the same datatype codes and bytes come back
    back = pc.create_cloud_from_array(cloud.header, arr)
    assert [(f.name, f.offset, f.datatype, f.count) for f in back.fields] == \
        [(f.name, f.offset, f.datatype, f.count) for f in fields]
    assert bytes(back.data) == bytes(cloud.data)


def test_count_greater_than_one_is_a_subarray_and_spreads_in_numpy():
    fields = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32),
              field("normal", 12, FLOAT32, 3), field("flags", 24, UINT8, 2)]
    point_step = 28  # 2 bytes of padding
    rows = [(1.0, 2.0, 3.0, [0.0, 0.6, 0.8], [7, 9]), (4.0, 5.0, 6.0, [1.0, 0.0, 0.0], [1, 2])]
    cloud = raw_cloud(fields, point_step, pack_points(fields, point_step, rows), 2)
    arr = pc.read_points(cloud)
    assert arr["normal"].shape == (2, 3)
    np.testing.assert_allclose(arr["normal"][0], [0.0, 0.6, 0.8], rtol=1e-6)
    np.testing.assert_array_equal(arr["flags"], [[7, 9], [1, 2]])
    table = pc.read_points_numpy(cloud, field_names=["x", "normal", "flags"])
    assert table.shape == (2, 1 + 3 + 2)
    np.testing.assert_allclose(table[1], [4.0, 1.0, 0.0, 0.0, 1.0, 2.0])
    back = pc.create_cloud_from_array(cloud.header, arr)
    assert [(f.name, f.count) for f in back.fields] == [(f.name, f.count) for f in fields]
    assert bytes(back.data) == bytes(cloud.data)


def test_odd_point_step_22_velodyne_layout():
    rng = np.random.default_rng(2)
    rows = velodyne_rows(101, rng)
    data = pack_points(VELODYNE_FIELDS, 22, rows)
    cloud = raw_cloud(VELODYNE_FIELDS, 22, data, len(rows))
    arr = pc.read_points(cloud)
    assert arr.dtype.itemsize == 22 and arr.shape == (101,)
    expected = np.array(rows)
    for j, name in enumerate(["x", "y", "z", "intensity", "ring", "time"]):
        np.testing.assert_allclose(arr[name].astype(float), expected[:, j], rtol=1e-6,
                                   atol=1e-6)
    xyz, mask = pc.read_xyz(cloud)
    assert xyz.dtype == np.float64 and xyz.shape == (101, 3) and mask.all()
    np.testing.assert_allclose(xyz, expected[:, :3], rtol=1e-6)


def test_padding_between_fields_is_ignored():
    fields = [field("x", 0, FLOAT32), field("y", 8, FLOAT32), field("z", 16, FLOAT32)]
    rows = [(1.5, -2.5, 3.25), (0.0, 1.0, -1.0)]
    data = bytearray(pack_points(fields, 24, rows))
    for k in range(2):  # garbage in the padding must not leak into values
        for off in (4, 5, 6, 7, 12, 13, 14, 15, 20, 21, 22, 23):
            data[24 * k + off] = 0xAB
    cloud = raw_cloud(fields, 24, bytes(data), 2)
    np.testing.assert_array_equal(pc.read_points_numpy(cloud), np.array(rows))


def test_big_endian_cloud():
    rng = np.random.default_rng(3)
    rows = velodyne_rows(17, rng)
    data = pack_points(VELODYNE_FIELDS, 22, rows, order=">")
    cloud = raw_cloud(VELODYNE_FIELDS, 22, data, len(rows), bigendian=True)
    arr = pc.read_points(cloud)
    assert arr.dtype["x"].byteorder == ">"
    np.testing.assert_allclose(arr["x"], [r[0] for r in rows], rtol=1e-6)
    np.testing.assert_array_equal(arr["ring"], [r[4] for r in rows])
    xyz, _ = pc.read_xyz(cloud)
    np.testing.assert_allclose(xyz, np.array(rows)[:, :3], rtol=1e-6)
    # encode keeps the byte order, and the bytes are the big-endian ones
    back = pc.create_cloud_from_array(cloud.header, arr)
    assert back.is_bigendian and bytes(back.data) == data
    # the times of a big-endian cloud decode too
    times = pc.point_stamps_ns(cloud)
    np.testing.assert_allclose(times.stamps_ns - HEADER_NS,
                               np.array([r[5] for r in rows]) * 1e9, atol=100)


def test_organised_cloud_with_row_padding():
    fields = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32)]
    height, width, pad = 4, 5, 8
    row_step = width * 12 + pad
    data = bytearray()
    for r in range(height):
        data += pack_points(fields, 12, [(r, c, r * 10 + c) for c in range(width)])
        data += b"\xee" * pad
    cloud = raw_cloud(fields, 12, bytes(data), width, height, row_step=row_step)
    grid = pc.read_points(cloud, reshape_organized_cloud=True)
    assert grid.shape == (height, width)
    assert np.shares_memory(grid, cloud.data)
    np.testing.assert_array_equal(grid["x"][:, 0], np.arange(height))
    np.testing.assert_array_equal(grid["y"][0], np.arange(width))
    flat = pc.read_points(cloud)
    assert flat.shape == (height * width,)
    np.testing.assert_array_equal(flat["z"], [r * 10 + c for r in range(height)
                                              for c in range(width)])
    xyz, mask = pc.read_xyz(cloud)
    assert xyz.shape == (20, 3) and mask.all()
    # encoding an organised array gives height/width and a dense row_step
    back = pc.create_cloud_from_array(cloud.header, np.ascontiguousarray(grid))
    assert (back.height, back.width, back.row_step) == (height, width, width * 12)
    np.testing.assert_array_equal(pc.read_points_numpy(back), pc.read_points_numpy(cloud))


def test_nan_points_skip_nans_and_is_dense():
    fields = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32),
              field("intensity", 12, FLOAT32)]
    nan = float("nan")
    rows = [(1, 2, 3, 10), (nan, nan, nan, 11), (4, nan, 6, 12), (7, 8, 9, 13),
            (float("inf"), 0, 0, 14)]
    cloud = raw_cloud(fields, 16, pack_points(fields, 16, rows), len(rows), dense=False)
    assert len(pc.read_points(cloud)) == 5
    kept = pc.read_points(cloud, skip_nans=True)
    np.testing.assert_array_equal(kept["intensity"], [10, 13])
    xyz, mask = pc.read_xyz(cloud)
    np.testing.assert_array_equal(mask, [True, False, False, True, False])
    np.testing.assert_array_equal(xyz, [[1, 2, 3], [7, 8, 9]])
    xyz_all, _ = pc.read_xyz(cloud, skip_nans=False)
    assert xyz_all.shape == (5, 3) and np.isnan(xyz_all[1]).all()
    assert pc.read_points_numpy(cloud, skip_nans=True).shape == (2, 4)
    # create_cloud_from_array derives is_dense from the points
    arr = pc.read_points(cloud)
    assert pc.create_cloud_from_array(cloud.header, arr).is_dense is False
    assert pc.create_cloud_from_array(cloud.header, kept).is_dense is True


def test_read_points_is_a_zero_copy_view_of_the_deserialised_buffer():
    rng = np.random.default_rng(4)
    rows = velodyne_rows(50, rng)
    cloud = raw_cloud(VELODYNE_FIELDS, 22, pack_points(VELODYNE_FIELDS, 22, rows), 50)
    received = msgs.deserialize(msgs.serialize(cloud), "sensor_msgs/msg/PointCloud2")
    arr = pc.read_points(received)
    assert np.shares_memory(arr, received.data)
    sub = pc.read_points(received, field_names=["x", "time"])
    assert sub.dtype.names == ("x", "time") and np.shares_memory(sub, received.data)
    np.testing.assert_allclose(sub["time"], [r[5] for r in rows], atol=1e-7)
    # skip_nans copies (the caller may keep the result)
    assert not np.shares_memory(pc.read_points(received, skip_nans=True), received.data)
    with pytest.raises(pc.CloudError) as err:
        pc.read_points(received, field_names=["x", "nope"])
    assert err.value.reason == "missing_field"


def test_read_points_numpy_columns_and_dtype():
    rows = [(1.0, 2.0, 3.0, 4.0, 5, -0.05), (6.0, 7.0, 8.0, 9.0, 10, -0.01)]
    cloud = raw_cloud(VELODYNE_FIELDS, 22, pack_points(VELODYNE_FIELDS, 22, rows), 2)
    table = pc.read_points_numpy(cloud)
    assert table.shape == (2, 6) and table.dtype == np.float64
    np.testing.assert_allclose(table, np.array(rows), rtol=1e-6)
    ring = pc.read_points_numpy(cloud, field_names=["ring"], dtype=np.int64)
    assert ring.dtype == np.int64 and ring[:, 0].tolist() == [5, 10]
    empty = raw_cloud(VELODYNE_FIELDS, 22, b"", 0)
    assert pc.read_points_numpy(empty).shape == (0, 6)
    assert pc.read_xyz(empty)[0].shape == (0, 3)


def test_create_cloud_variants_round_trip():
    header = msgs.make_header(HEADER_NS, "lidar")
    rows = [(1.0, 2.0, 3.0, 4.0, 5, -0.05), (6.0, 7.0, 8.0, 9.0, 10, -0.01)]
    expected = pack_points(VELODYNE_FIELDS, 22, rows)
    from_tuples = pc.create_cloud(header, VELODYNE_FIELDS, rows)
    from_table = pc.create_cloud(header, VELODYNE_FIELDS, np.array(rows))
    for cloud in (from_tuples, from_table):
        assert cloud.point_step == 22 and cloud.row_step == 44 and cloud.width == 2
        assert bytes(cloud.data) == expected
    xyz = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9.5]])
    c32 = pc.create_cloud_xyz32(header, xyz)
    assert [(f.name, f.offset, f.datatype) for f in c32.fields] == \
        [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)]
    assert bytes(c32.data) == struct.pack("<9f", *xyz.ravel())
    np.testing.assert_array_equal(pc.read_xyz(c32)[0], xyz)


def test_serialize_deserialize_round_trip_is_byte_identical():
    rng = np.random.default_rng(5)
    rows = velodyne_rows(33, rng)
    cloud = raw_cloud(VELODYNE_FIELDS, 22, pack_points(VELODYNE_FIELDS, 22, rows), 33)
    data = msgs.serialize(cloud)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
    back = msgs.deserialize(data, "sensor_msgs/msg/PointCloud2")
    assert msgs.stamp_to_ns(back.header.stamp) == HEADER_NS
    assert [(f.name, f.offset, f.datatype, f.count) for f in back.fields] == \
        [(f.name, f.offset, f.datatype, f.count) for f in VELODYNE_FIELDS]
    assert (back.width, back.height, back.point_step, back.row_step, back.is_dense) == \
        (33, 1, 22, 726, True)
    assert bytes(back.data) == bytes(cloud.data)
    assert msgs.serialize(back) == data
    arr = pc.read_points(back)
    again = msgs.serialize(pc.create_cloud_from_array(back.header, arr, is_dense=True))
    assert again == data


# -- per-point time normalisation --------------------------------------------------------------

XYZ = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, FLOAT32)]


def _time_cloud(time_fields, point_step, time_values):
    """Cloud of len(time_values[0]) points with xyz = i and the given time columns."""
    n = len(time_values[0])
    fields = XYZ + list(time_fields)
    rows = [(float(i), 0.0, 0.0, *(col[i] for col in time_values)) for i in range(n)]
    return raw_cloud(fields, point_step, pack_points(fields, point_step, rows), n)


REL_S = np.linspace(0.0, 0.0999, 64)  # a 10 Hz sweep


@pytest.mark.parametrize("case", ["velodyne", "velodyne_negative", "ouster", "autoware",
                                  "hesai", "livox", "livox_abs_only", "kiss_t",
                                  "kiss_timestamp"])
def test_point_time_conventions(case):
    rel_ns = np.round(REL_S * 1e9).astype(np.int64)
    abs_s = HEADER_NS * 1e-9 + REL_S
    tol = 100  # ns: float32 seconds carry ~7 ns at 0.1 s
    if case == "velodyne":
        cloud = _time_cloud([field("time", 12, FLOAT32)], 16, [REL_S.astype(np.float32)])
        expected, name, convention = HEADER_NS + rel_ns, "time", "relative"
    elif case == "velodyne_negative":  # header stamped at the END of the sweep
        cloud = _time_cloud([field("time", 12, FLOAT32)], 16, [(REL_S - 0.0999)])
        expected = HEADER_NS + rel_ns - 99_900_000
        name, convention = "time", "relative"
    elif case == "ouster":
        cloud = _time_cloud([field("t", 12, UINT32)], 16, [rel_ns])
        expected, name, convention, tol = HEADER_NS + rel_ns, "t", "relative", 0
    elif case == "autoware":
        cloud = _time_cloud([field("intensity", 12, UINT8), field("time_stamp", 13, UINT32)],
                            17, [np.zeros(64, int), rel_ns])
        expected, name, convention, tol = HEADER_NS + rel_ns, "time_stamp", "relative", 0
    elif case == "hesai":
        cloud = _time_cloud([field("timestamp", 16, FLOAT64)], 24, [abs_s])
        expected, name, convention, tol = HEADER_NS + rel_ns, "timestamp", "absolute", 1000
    elif case == "livox":  # offset_time (rel ns) preferred over timestamp (abs ns, float64)
        cloud = _time_cloud([field("offset_time", 12, UINT32), field("timestamp", 16, FLOAT64)],
                            24, [rel_ns, (HEADER_NS + rel_ns).astype(np.float64)])
        expected, name, convention, tol = HEADER_NS + rel_ns, "offset_time", "relative", 0
    elif case == "livox_abs_only":
        cloud = _time_cloud([field("timestamp", 16, FLOAT64)], 24,
                            [(HEADER_NS + rel_ns).astype(np.float64)])
        expected, name, convention, tol = HEADER_NS + rel_ns, "timestamp", "absolute", 512
    elif case == "kiss_t":
        cloud = _time_cloud([field("t", 16, FLOAT64)], 24, [REL_S])
        expected, name, convention = HEADER_NS + rel_ns, "t", "relative"
    else:
        cloud = _time_cloud([field("timestamp", 12, FLOAT32)], 16, [REL_S.astype(np.float32)])
        expected, name, convention = HEADER_NS + rel_ns, "timestamp", "relative"
    times = pc.point_stamps_ns(cloud)
    assert times.source == f"field:{name}" and times.field == name
    assert times.convention == convention
    assert times.stamps_ns.dtype == np.int64 and times.stamps_ns.shape == (64,)
    assert np.abs(times.stamps_ns - expected).max() <= tol
    assert times.valid.all()
    # passing the decoded array gives the same answer
    again = pc.point_stamps_ns(cloud, pc.read_points(cloud))
    np.testing.assert_array_equal(again.stamps_ns, times.stamps_ns)


def test_no_time_field_is_reported_as_none():
    cloud = pc.create_cloud_xyz32(msgs.make_header(HEADER_NS, "l"), np.ones((5, 3)))
    times = pc.point_stamps_ns(cloud)
    assert times.source == "none" and times.stamps_ns is None and times.field is None


def test_nan_times_are_marked_invalid():
    rel = REL_S.astype(np.float32).copy()
    rel[3] = np.nan
    cloud = _time_cloud([field("time", 12, FLOAT32)], 16, [rel])
    times = pc.point_stamps_ns(cloud)
    assert not times.valid[3] and times.valid.sum() == 63


# -- rejection of malformed clouds ------------------------------------------------------------

def _good(n=4):
    rows = [(float(i), 1.0, 2.0, 3.0, i, 0.0) for i in range(n)]
    return dict(fields=list(VELODYNE_FIELDS), point_step=22,
                data=pack_points(VELODYNE_FIELDS, 22, rows), width=n)


def _reason(cloud, **caps) -> str:
    with pytest.raises(pc.CloudError) as err:
        pc.validate_cloud(cloud, **caps)
    assert err.value.detail
    assert str(err.value).startswith(err.value.reason)
    return err.value.reason


def test_good_cloud_validates():
    dtype = pc.validate_cloud(raw_cloud(**_good()))
    assert dtype.itemsize == 22 and dtype.names[-1] == "time"


def test_rejects_short_and_long_data():
    g = _good()
    assert _reason(raw_cloud(**{**g, "data": g["data"][:-1]})) == "truncated_data"
    assert _reason(raw_cloud(**{**g, "data": g["data"] + b"\0"})) == "data_length_mismatch"


def test_rejects_row_step_smaller_than_a_row():
    g = _good()
    cloud = raw_cloud(**g, row_step=22 * 4 - 1)
    assert _reason(cloud) == "bad_row_step"


def test_rejects_field_past_point_step():
    g = _good()
    fields = g["fields"][:-1] + [field("time", 19, FLOAT32)]  # 19 + 4 > 22
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "field_past_point_step"
    # far past (numpy itself could not even build such a dtype)
    fields = g["fields"][:-1] + [field("time", 200, FLOAT64)]
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "field_past_point_step"
    with pytest.raises(pc.CloudError) as err:
        pc.read_points(raw_cloud(**{**g, "fields": fields}))
    assert err.value.reason == "field_past_point_step"


def test_rejects_duplicate_names_even_at_the_same_offset():
    g = _good()
    fields = g["fields"][:-1] + [field("ring", 18, FLOAT32)]
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "duplicate_field"
    fields = g["fields"] + [field("time", 18, FLOAT32)]
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "duplicate_field"


def test_rejects_unknown_datatype_and_zero_count():
    g = _good()
    for bad in (0, 9, 255):
        fields = g["fields"][:-1] + [field("time", 18, bad)]
        assert _reason(raw_cloud(**{**g, "fields": fields})) == "unknown_datatype"
    fields = g["fields"][:-1] + [field("time", 18, FLOAT32, count=0)]
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "zero_count"


def test_rejects_overlapping_fields():
    g = _good()
    fields = g["fields"][:-1] + [field("time", 16, FLOAT32)]  # over ring (16..18)
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "overlapping_fields"


def test_rejects_width_height_overflow():
    g = _good()
    cloud = raw_cloud(**{**g, "width": 2**31}, height=2**31, row_step=22 * 4)
    assert _reason(cloud) == "size_overflow"
    cloud = raw_cloud(**{**g, "width": 2**32 - 1}, height=2**32 - 1, row_step=2**32 - 1)
    assert _reason(cloud) == "size_overflow"


def test_rejects_clouds_without_xyz():
    g = _good()
    fields = [f for f in g["fields"] if f.name != "z"]
    assert _reason(raw_cloud(**{**g, "fields": fields})) == "no_xyz"
    fields = [field("x", 0, FLOAT32), field("y", 4, FLOAT32), field("z", 8, UINT16)]
    assert _reason(raw_cloud(fields, 12, bytes(12), 1)) == "xyz_not_float"
    # without require_xyz a non-spatial cloud is fine
    assert pc.validate_cloud(raw_cloud(**{**g, "fields": [g["fields"][3]]}),
                             require_xyz=False).names == ("intensity",)


def test_rejects_oversized_beyond_the_cap():
    g = _good(100)
    cloud = raw_cloud(**g)
    assert _reason(cloud, max_bytes=22 * 100 - 1) == "oversized"
    assert _reason(cloud, max_points=99) == "too_many_points"
    pc.validate_cloud(cloud, max_bytes=22 * 100, max_points=100)
    with pytest.raises(pc.CloudError) as err:
        pc.read_xyz(cloud, max_bytes=1000)
    assert err.value.reason == "oversized"


def test_rejects_zero_point_step_with_points():
    g = _good()
    assert _reason(raw_cloud(**{**g, "point_step": 0, "data": b""}, row_step=0)) == \
        "bad_point_step"
