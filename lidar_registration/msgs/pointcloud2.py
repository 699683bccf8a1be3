"""sensor_msgs/PointCloud2 <-> numpy, with the API shape of ``sensor_msgs_py.point_cloud2``.

- :func:`dtype_from_fields` builds a structured dtype with explicit offsets and
  ``itemsize = point_step``, so padding and odd point steps (22 bytes is common)
  survive; big-endian clouds get big-endian dtypes.
- :func:`read_points` returns a structured array that is a zero-copy view of the
  message buffer where the layout allows it: copy it before keeping it.
- :func:`validate_cloud` rejects malformed clouds with a :class:`CloudError`
  carrying a short machine-readable ``reason``.
- :func:`point_stamps_ns` normalises the per-point time fields of real drivers to
  absolute nanoseconds, and says plainly when a layout has none.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lidar_registration import msgs
from lidar_registration.arrays import finite_rows

__all__ = [
    "INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "FLOAT32", "FLOAT64",
    "CloudError",
    "PointTimes",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MAX_BYTES",
    "dtype_from_fields",
    "fields_from_dtype",
    "validate_cloud",
    "read_points",
    "read_points_numpy",
    "read_xyz",
    "xyz_columns",
    "copy_points",
    "create_cloud",
    "create_cloud_from_array",
    "create_cloud_xyz32",
    "point_stamps_ns",
    "cloud_num_points",
]

INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = 1, 2, 3, 4, 5, 6, 7, 8

_DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype("i1"),
    UINT8: np.dtype("u1"),
    INT16: np.dtype("i2"),
    UINT16: np.dtype("u2"),
    INT32: np.dtype("i4"),
    UINT32: np.dtype("u4"),
    FLOAT32: np.dtype("f4"),
    FLOAT64: np.dtype("f8"),
}
_DTYPE_TO_DATATYPE: dict[tuple[str, int], int] = {
    (dt.kind, dt.itemsize): code for code, dt in _DATATYPES.items()
}

#: default caps for one cloud (configurable per node)
DEFAULT_MAX_POINTS = 5_000_000
DEFAULT_MAX_BYTES = 256 * 1024 * 1024


class CloudError(ValueError):
    """A malformed or unusable PointCloud2. ``reason`` is a short snake_case code."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class PointTimes:
    """Absolute per-point times of a cloud.

    ``stamps_ns`` is int64 absolute nanoseconds on the sensor's clock, or None when
    the layout has no usable time field (``source == "none"``). ``valid`` marks
    points whose time was finite. ``convention`` is ``"relative"`` (offset from the
    header stamp) or ``"absolute"``; ``field`` the field it came from.
    """

    stamps_ns: np.ndarray | None
    valid: np.ndarray | None
    source: str
    field: str | None
    convention: str | None


def cloud_num_points(cloud: Any) -> int:
    return int(cloud.width) * int(cloud.height)


def _field_items(fields: Iterable[Any]) -> list[tuple[str, int, int, int]]:
    return [(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in fields]


def dtype_from_fields(fields: Iterable[Any], point_step: int | None = None,
                      is_bigendian: bool = False) -> np.dtype:
    """Structured dtype for a PointField list (explicit offsets, ``itemsize = point_step``).

    ``count > 1`` becomes a sub-array field. Raises :class:`CloudError` for unknown
    datatypes, ``count == 0`` and duplicate names.
    """
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    order = ">" if is_bigendian else "<"
    end = 0
    for name, offset, datatype, count in _field_items(fields):
        if datatype not in _DATATYPES:
            raise CloudError("unknown_datatype", f"field {name!r} has datatype {datatype}")
        if count < 1:
            raise CloudError("zero_count", f"field {name!r} has count {count}")
        if name in names:
            raise CloudError("duplicate_field", f"field {name!r} appears twice")
        base = _DATATYPES[datatype].newbyteorder(order)
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
        if offset < 0:
            raise CloudError("field_past_point_step", f"field {name!r} has offset {offset}")
        end = max(end, offset + base.itemsize * count)
    itemsize = end if point_step is None else int(point_step)
    if itemsize < end:
        raise CloudError("field_past_point_step",
                         f"fields end at byte {end}, beyond point_step {itemsize}")
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": itemsize})
    except (ValueError, TypeError) as exc:  # e.g. a name numpy cannot use
        raise CloudError("bad_fields", f"no dtype for fields {names!r}: {exc}") from None


def fields_from_dtype(dtype: np.dtype) -> list[Any]:
    """PointField list for a structured dtype (sub-array fields give ``count > 1``)."""
    fields = []
    for name in dtype.names:
        ftype, offset = dtype.fields[name][:2]
        count = 1
        if ftype.subdtype is not None:
            ftype, shape = ftype.subdtype
            count = int(np.prod(shape))
        code = _DTYPE_TO_DATATYPE.get((ftype.kind, ftype.itemsize))
        if code is None:
            raise ValueError(f"field {name!r}: dtype {ftype} has no PointField datatype")
        fields.append(msgs.PointField(name=name, offset=int(offset), datatype=code, count=count))
    return fields


def validate_cloud(cloud: Any, max_points: int = DEFAULT_MAX_POINTS,
                   max_bytes: int = DEFAULT_MAX_BYTES, require_xyz: bool = True) -> np.dtype:
    """Check a PointCloud2's layout; return its point dtype or raise :class:`CloudError`.

    Reasons: ``oversized``, ``too_many_points``, ``size_overflow``, ``bad_point_step``,
    ``bad_row_step``, ``truncated_data``, ``data_length_mismatch``, ``unknown_datatype``,
    ``zero_count``, ``duplicate_field``, ``field_past_point_step``, ``overlapping_fields``,
    ``no_xyz``, ``xyz_not_float``, ``bad_fields``.
    """
    width, height = int(cloud.width), int(cloud.height)
    point_step, row_step = int(cloud.point_step), int(cloud.row_step)
    n_data = len(cloud.data)
    n_points = width * height
    if n_data > max_bytes:
        raise CloudError("oversized", f"{n_data} bytes of data exceeds the cap of {max_bytes}")
    if width < 0 or height < 0 or point_step < 0 or row_step < 0:
        raise CloudError("size_overflow", "negative size field")
    if n_points >= 2**32 or n_points * max(point_step, 1) >= 2**63:
        raise CloudError("size_overflow", f"width*height = {width}*{height} overflows")
    if n_points > max_points:
        raise CloudError("too_many_points", f"{n_points} points exceeds the cap of {max_points}")
    if n_points > 0 and point_step == 0:
        raise CloudError("bad_point_step", "point_step is 0")
    if height > 0 and row_step < width * point_step:
        raise CloudError("bad_row_step",
                         f"row_step {row_step} < width*point_step {width * point_step}")
    expected = row_step * height
    if n_data < expected:
        raise CloudError("truncated_data", f"data has {n_data} bytes, row_step*height is "
                                           f"{expected}")
    if n_data != expected:
        raise CloudError("data_length_mismatch",
                         f"data has {n_data} bytes, row_step*height is {expected}")
    items = _field_items(cloud.fields)
    spans = []
    seen: set[str] = set()
    for name, offset, datatype, count in items:
        if name in seen:
            raise CloudError("duplicate_field", f"field {name!r} appears twice")
        seen.add(name)
        if datatype not in _DATATYPES:
            raise CloudError("unknown_datatype", f"field {name!r} has datatype {datatype}")
        if count < 1:
            raise CloudError("zero_count", f"field {name!r} has count {count}")
        size = _DATATYPES[datatype].itemsize * count
        if offset < 0 or (point_step and offset + size > point_step):
            raise CloudError("field_past_point_step",
                             f"field {name!r} spans bytes {offset}..{offset + size} beyond "
                             f"point_step {point_step}")
        spans.append((offset, offset + size, name))
    spans.sort()
    for (_, end_a, name_a), (start_b, _, name_b) in zip(spans, spans[1:]):
        if start_b < end_a:
            raise CloudError("overlapping_fields", f"fields {name_a!r} and {name_b!r} overlap")
    dtype = dtype_from_fields(cloud.fields, point_step or None, bool(cloud.is_bigendian))
    if require_xyz:
        names = {i[0]: i for i in items}
        missing = [c for c in "xyz" if c not in names]
        if missing:
            raise CloudError("no_xyz", f"no field(s) {', '.join(missing)}")
        for c in "xyz":
            if names[c][2] not in (FLOAT32, FLOAT64) or names[c][3] != 1:
                raise CloudError("xyz_not_float", f"field {c!r} is not a scalar float")
    return dtype


def _structured_view(cloud: Any, dtype: np.dtype) -> np.ndarray:
    width, height = int(cloud.width), int(cloud.height)
    point_step, row_step = int(cloud.point_step), int(cloud.row_step)
    buf = cloud.data
    if not isinstance(buf, np.ndarray):
        buf = np.frombuffer(buf, dtype=np.uint8)
    if width * height == 0:
        return np.zeros((height, width), dtype=dtype)
    if row_step == width * point_step:
        return np.frombuffer(buf, dtype=dtype, count=width * height).reshape(height, width)
    return np.ndarray(shape=(height, width), dtype=dtype, buffer=buf,
                      strides=(row_step, point_step))


def _finite_xyz_mask(arr: np.ndarray) -> np.ndarray:
    return np.isfinite(arr["x"]) & np.isfinite(arr["y"]) & np.isfinite(arr["z"])


def _all_finite_xyz(arr: np.ndarray) -> bool:
    """``_finite_xyz_mask(arr).all()`` in one pass: the sum ``x + y + z`` is finite when all
    three are (only a sum overflowing from huge finite values, or a NaN/inf, is not: then the
    exact per-field check decides)."""
    x, y, z = arr["x"], arr["y"], arr["z"]
    with np.errstate(over="ignore", invalid="ignore"):
        total = np.add(x, y)
        total += z
    if np.isfinite(total).all():
        return True
    return bool(_finite_xyz_mask(arr).all())


def read_points(cloud: Any, field_names: Sequence[str] | None = None, skip_nans: bool = False,
                reshape_organized_cloud: bool = False, validate: bool = True,
                dtype: np.dtype | None = None, **caps: int) -> np.ndarray:
    """Structured array of a cloud's points (a view of the buffer where possible).

    ``field_names`` selects fields (a view keeping the itemsize); ``skip_nans``
    drops points with a non-finite x, y or z (this copies); organised clouds come
    back flat unless ``reshape_organized_cloud``. ``dtype``: the point dtype that
    :func:`validate_cloud` already returned for this cloud (it is not validated again).
    """
    if dtype is None:
        dtype = validate_cloud(cloud, require_xyz=skip_nans, **caps) if validate else \
            dtype_from_fields(cloud.fields, cloud.point_step, bool(cloud.is_bigendian))
    arr = _structured_view(cloud, dtype)
    if field_names is not None:
        missing = [n for n in field_names if n not in dtype.names]
        if missing:
            raise CloudError("missing_field", f"no field(s) {missing}")
    if skip_nans:
        mask = _finite_xyz_mask(arr)
        arr = arr[mask]
        if field_names is not None:
            arr = arr[list(field_names)]
        return arr
    if field_names is not None:
        arr = arr[list(field_names)]
    return arr if reshape_organized_cloud else arr.reshape(-1)


def copy_points(points: np.ndarray) -> np.ndarray:
    """C-contiguous copy of a structured point array (e.g. of :func:`read_points`' view).

    Copied as raw bytes when the source is contiguous: numpy's structured-array copy
    (``np.array(a)``, ``a.copy()``), even between equal dtypes, goes field by field
    and is ~40x slower than the bytes.
    """
    a = np.asarray(points)
    if a.dtype.names is None or not a.flags.c_contiguous or a.ndim == 0 or a.size == 0:
        return np.array(a, copy=True, order="C")
    out = np.empty(a.shape, dtype=a.dtype)
    out.view(np.uint8)[...] = a.view(np.uint8)
    return out


def read_points_numpy(cloud: Any, field_names: Sequence[str] | None = None,
                      skip_nans: bool = False, dtype: Any = np.float64) -> np.ndarray:
    """(N, k) array of the selected fields (count > 1 fields spread over columns)."""
    arr = read_points(cloud, field_names=field_names, skip_nans=skip_nans)
    names = arr.dtype.names if field_names is None else list(field_names)
    cols = []
    for name in names:
        col = np.asarray(arr[name], dtype=dtype)
        cols.append(col.reshape(len(arr), int(np.prod(col.shape[1:], dtype=np.int64))))
    if not cols:
        return np.zeros((len(arr), 0), dtype=dtype)
    return np.concatenate(cols, axis=1)


def read_xyz(cloud: Any, skip_nans: bool = True, **caps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz (M, 3) float64, mask (N,) bool)``: coordinates and which points were kept."""
    dtype = validate_cloud(cloud, **caps)
    arr = _structured_view(cloud, dtype).reshape(-1)
    xyz = np.empty((len(arr), 3), dtype=np.float64)
    xyz[:, 0] = arr["x"]
    xyz[:, 1] = arr["y"]
    xyz[:, 2] = arr["z"]
    mask = finite_rows(xyz)
    if skip_nans and not mask.all():
        return xyz[mask], mask
    return xyz, mask


def xyz_columns(points: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    """(N, 3) x, y, z of ``read_points``' array in ``dtype``, column-major (the transpose
    of a C-ordered (3, N) array: each coordinate is one contiguous column).

    Each field is converted into its own contiguous row: numpy writes a contiguous
    destination several times faster than a column of an (N, 3) array, and the values are
    bit for bit what ``xyz[:, k] = points[name]`` gives (NaN payloads and big-endian fields
    included); per-coordinate passes and gathers are faster on contiguous columns too.
    Non-finite rows are kept (``finite_rows`` of the result says which)."""
    arr = points.reshape(-1)
    cols = np.empty((3, arr.size), dtype=dtype)
    for k, name in enumerate("xyz"):
        cols[k] = arr[name]
    return cols.T


def create_cloud_from_array(header: Any, points: np.ndarray, is_dense: bool | None = None,
                            height: int | None = None) -> Any:
    """PointCloud2 from a structured array (fields, offsets and point_step from its dtype)."""
    arr = np.ascontiguousarray(points)
    if arr.dtype.names is None:
        raise ValueError("create_cloud_from_array needs a structured array")
    if arr.ndim == 2 and height is None:
        height = arr.shape[0]
    flat = arr.reshape(-1)
    n = len(flat)
    h = 1 if height is None else int(height)
    w = n // h if h else 0
    if h * w != n:
        raise ValueError(f"{n} points do not fill height {h}")
    big = set()  # byte order of every multi-byte field (sub-arrays by their base)
    for name in arr.dtype.names:
        base = arr.dtype.fields[name][0].base
        if base.itemsize > 1:
            big.add(base.byteorder == ">" or (base.byteorder == "=" and not np.little_endian))
    if len(big) > 1:
        raise ValueError("create_cloud_from_array: fields of mixed byte order")
    bigendian = big == {True}
    if is_dense is None:
        is_dense = bool(all(c in arr.dtype.names for c in "xyz") and
                        (n == 0 or _all_finite_xyz(flat)))
    data = flat.view(np.uint8).reshape(-1) if n else np.zeros(0, np.uint8)
    return msgs.PointCloud2(
        header=header, height=h, width=w, fields=fields_from_dtype(arr.dtype),
        is_bigendian=bigendian, point_step=arr.dtype.itemsize,
        row_step=arr.dtype.itemsize * w, data=data, is_dense=bool(is_dense))


def create_cloud(header: Any, fields: Sequence[Any], points: Any,
                 point_step: int | None = None) -> Any:
    """PointCloud2 from a PointField list and points (structured array, (N, k) array,
    or an iterable of tuples), like ``sensor_msgs_py.point_cloud2.create_cloud``."""
    dtype = dtype_from_fields(fields, point_step)
    if isinstance(points, np.ndarray) and points.dtype.names is not None:
        arr = np.zeros(points.shape, dtype=dtype)
        for name in dtype.names:
            arr[name] = points[name]
    else:
        rows = np.asarray(points) if not isinstance(points, np.ndarray) else points
        if rows.dtype.names is None and rows.ndim == 2:
            arr = np.zeros(len(rows), dtype=dtype)
            col = 0
            for name in dtype.names:
                sub = arr[name]
                width = 1 if sub.ndim == 1 else sub.shape[1]
                arr[name] = rows[:, col] if width == 1 else rows[:, col:col + width]
                col += width
        else:
            arr = np.array([tuple(p) for p in points], dtype=dtype)
    cloud = create_cloud_from_array(header, arr)
    cloud.fields = list(fields)
    return cloud


def create_cloud_xyz32(header: Any, points: np.ndarray) -> Any:
    """Cloud of x, y, z float32."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    arr = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    return create_cloud_from_array(header, arr)


# Known per-point time fields, in order of preference: (name, allowed kinds).
_TIME_FIELDS = ("time_stamp", "offset_time", "t", "time", "timestamp", "stamps", "time_offset")


def _median_abs_above(values: np.ndarray, threshold: float) -> bool:
    """``np.median(np.abs(values)) > threshold`` (False when empty) by counting: more than
    half the values above it decide without the partial sort; only the tie case (about
    half above) takes the exact median."""
    m = len(values)
    if m == 0:
        return False
    above = int(np.count_nonzero(np.abs(values) > threshold))
    if 2 * above >= m + 2:      # both middle values above (m even) / the middle one (m odd)
        return True
    if 2 * above <= m - 1:      # the upper middle value not above: nor their mean
        return False
    return float(np.median(np.abs(values))) > threshold


def _time_from_field(values: np.ndarray, name: str, header_ns: int
                     ) -> tuple[np.ndarray, np.ndarray, str]:
    v = np.asarray(values)
    if v.dtype.kind in "ui":
        ints = v.astype(np.int64)
        if v.dtype.itemsize == 8 or (len(ints) and name == "timestamp"
                                     and np.median(ints) > 10**15):
            return ints, np.ones(len(v), bool), "absolute"  # absolute ns (uint64)
        return header_ns + ints, np.ones(len(v), bool), "relative"  # relative ns
    f = v.astype(np.float64)
    valid = np.isfinite(f)
    all_valid = bool(valid.all())
    fz = f if all_valid else np.where(valid, f, 0.0)
    fv = f if all_valid else f[valid]
    # the median above 1e15 needs it above 1e8 (fewer values are above 1e15): relative times
    # (most clouds) are decided by one count
    if _median_abs_above(fv, 1e8):
        if _median_abs_above(fv, 1e15):  # absolute ns in a float (Livox)
            return fz.astype(np.int64), valid, "absolute"
        sec = np.floor(fz)  # absolute s (Hesai timestamp)
        return (sec.astype(np.int64) * 1_000_000_000 +
                np.round((fz - sec) * 1e9).astype(np.int64)), valid, "absolute"
    # relative s: header_ns + round(fz * 1e9) as int64, in place (fz is a temporary here)
    fz *= 1e9
    np.round(fz, out=fz)
    ns = fz.astype(np.int64)
    ns += header_ns
    return ns, valid, "relative"


def point_stamps_ns(cloud: Any, array: np.ndarray | None = None) -> PointTimes:
    """Absolute per-point times (int64 ns, sensor clock) from the cloud's time field.

    Recognised: Velodyne ``time`` (float32 s, relative), Ouster ``t`` (uint32 ns,
    relative), Autoware/nebula ``time_stamp`` (uint32 ns, relative), Hesai
    ``timestamp`` (float64 s, absolute), Livox ``offset_time`` (uint32 ns, relative)
    and ``timestamp`` (float64 ns, absolute), KISS-style ``t``/``timestamp``
    (float s, relative). A layout without one gives ``source == "none"``.
    """
    arr = read_points(cloud) if array is None else array.reshape(-1)
    names = arr.dtype.names or ()
    header_ns = msgs.stamp_to_ns(cloud.header.stamp)
    for name in _TIME_FIELDS:
        if name in names and arr.dtype.fields[name][0].subdtype is None:
            stamps, valid, convention = _time_from_field(arr[name], name, header_ns)
            return PointTimes(stamps, valid, f"field:{name}", name, convention)
    return PointTimes(None, None, "none", None, None)
