"""A corpus of malformed and hostile messages, and fault injection into bags.

Used by the reliability tests (every node must reject each item with a specific
reason and keep processing the next good message) and by ``inject_faults``, which
writes a copy of a bag with faults inserted, so the accounting of a whole
``process`` run can be checked: every input message ends as used or rejected.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lidar_registration import msgs
from lidar_registration.msgs import pointcloud2 as pc2

__all__ = ["HostileMessage", "hostile_clouds", "hostile_imu", "hostile_fixes",
           "hostile_odometry", "hostile_corpus", "velodyne_cloud", "inject_faults"]


@dataclass
class HostileMessage:
    """One bad message: ``topic`` (graph input name), type, the message, and what is wrong."""

    name: str
    topic: str
    typename: str
    msg: Any
    what: str


_VELODYNE_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                            "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})


def velodyne_cloud(stamp_ns: int, n: int = 1000, frame_id: str = "lidar", seed: int = 0,
                   sweep_s: float = 0.1) -> Any:
    """A plausible Velodyne-layout cloud (points on a 10 m cylinder, times over the sweep)."""
    rng = np.random.default_rng(seed)
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    arr = np.zeros(n, dtype=_VELODYNE_DTYPE)
    arr["x"] = 10 * np.cos(az)
    arr["y"] = 10 * np.sin(az)
    arr["z"] = rng.uniform(-1, 2, n)
    arr["intensity"] = rng.uniform(0, 100, n)
    arr["ring"] = np.arange(n) % 16
    arr["time"] = np.linspace(0, sweep_s, n, endpoint=False)
    return pc2.create_cloud_from_array(msgs.make_header(stamp_ns, frame_id), arr)


def _with(cloud: Any, **changes: Any) -> Any:
    out = copy.copy(cloud)
    for k, v in changes.items():
        setattr(out, k, v)
    return out


def _field(name: str, offset: int, datatype: int, count: int = 1) -> Any:
    return msgs.PointField(name=name, offset=offset, datatype=datatype, count=count)


def hostile_clouds(stamp_ns: int, topic: str = "/points") -> list[HostileMessage]:
    """PointCloud2 faults: layout errors, sizes, NaN/Inf, times, empty."""
    good = velodyne_cloud(stamp_ns)
    data = np.asarray(good.data)
    fields = list(good.fields)
    arr = pc2.read_points(good).copy()
    T = "sensor_msgs/msg/PointCloud2"
    out: list[tuple[str, Any, str]] = [
        ("truncated_data", _with(good, data=data[: len(data) // 2].copy()),
         "data shorter than row_step*height"),
        ("extra_data", _with(good, data=np.concatenate([data, data[:7]])),
         "data longer than row_step*height"),
        ("row_step_too_small", _with(good, row_step=good.row_step - 22),
         "row_step < width*point_step"),
        ("field_past_point_step", _with(good, fields=fields[:-1] + [_field("time", 20, 7)]),
         "time field runs past point_step 22"),
        ("overlapping_fields", _with(good, fields=[fields[0], _field("y", 2, 7)] + fields[2:]),
         "x and y overlap"),
        ("duplicate_field", _with(good, fields=fields + [_field("x", 0, 7)]),
         "two fields named x"),
        ("unknown_datatype", _with(good, fields=fields[:3] + [_field("intensity", 12, 9)]),
         "datatype 9"),
        ("zero_count", _with(good, fields=fields[:3] + [_field("intensity", 12, 7, 0)]),
         "count 0"),
        ("giant_width_height", _with(good, width=2**31, height=2**31),
         "width*height overflows"),
        ("no_xyz", _with(good, fields=fields[3:]), "no x/y/z fields"),
        ("xyz_integer", _with(good, fields=[_field("x", 0, 5), _field("y", 4, 5),
                                            _field("z", 8, 5)] + fields[3:]),
         "x/y/z of integer type"),
        ("zero_points", _with(good, width=0, row_step=0, data=np.zeros(0, np.uint8)),
         "an empty cloud"),
        ("zero_point_step", _with(good, point_step=0, row_step=0),
         "point_step 0 with points"),
    ]
    nan = arr.copy()
    nan["x"][::3] = np.nan
    nan["z"][1::7] = np.inf
    out.append(("some_nan_inf", pc2.create_cloud_from_array(good.header, nan),
                "a third of the points NaN/Inf (usable: the rest must be processed)"))
    alln = arr.copy()
    alln["x"][:] = np.nan
    out.append(("all_nan", pc2.create_cloud_from_array(good.header, alln), "every point NaN"))
    far = arr.copy()
    far["time"] = np.linspace(-50.0, 50.0, len(far))
    out.append(("times_outside_sweep", pc2.create_cloud_from_array(good.header, far),
                "per-point times spanning 100 s"))
    nant = arr.copy()
    nant["time"][::2] = np.nan
    out.append(("time_nan", pc2.create_cloud_from_array(good.header, nant),
                "half the per-point times NaN"))
    wrong_t = np.zeros(len(arr), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("time", "<i2")])
    for c in "xyz":
        wrong_t[c] = arr[c]
    wrong_t["time"] = -5
    out.append(("time_wrong_type", pc2.create_cloud_from_array(good.header, wrong_t),
                "time field int16 with negative values"))
    huge = arr["x"].copy()
    coords = arr.copy()
    coords["x"] = huge * 1e30
    out.append(("absurd_coordinates", pc2.create_cloud_from_array(good.header, coords),
                "coordinates of 1e31 m"))
    out.append(("stamp_zero", _with(good, header=msgs.make_header(0, "lidar")),
                "header stamp 0"))
    out.append(("empty_frame_id", _with(good, header=msgs.make_header(stamp_ns, "")),
                "empty frame_id"))
    out.append(("stamp_nanosec_overflow", _with(good, header=_overflowed_header(good.header)),
                "header stamp with nanosec >= 1e9 (sec one less)"))
    return [HostileMessage(n, topic, T, m, w) for n, m, w in out]


def _overflowed_header(header: Any) -> Any:
    """The same instant written malformed: ``sec - 1`` and ``nanosec + 1e9``."""
    stamp = msgs.TYPESTORE.types["builtin_interfaces/msg/Time"](
        sec=int(header.stamp.sec) - 1, nanosec=int(header.stamp.nanosec) + 1_000_000_000)
    return msgs.TYPESTORE.types["std_msgs/msg/Header"](stamp=stamp, frame_id=header.frame_id)


def _imu(stamp_ns: int, frame: str = "base_link") -> Any:
    return msgs.Imu(
        header=msgs.make_header(stamp_ns, frame),
        orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.array([-1.0] + [0.0] * 8),
        angular_velocity=msgs.Vector3(x=0.0, y=0.0, z=0.01),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=msgs.Vector3(x=0.1, y=0.0, z=9.81),
        linear_acceleration_covariance=np.zeros(9))


def hostile_imu(stamp_ns: int, topic: str = "/imu/data") -> list[HostileMessage]:
    T = "sensor_msgs/msg/Imu"
    items = []
    m = _imu(stamp_ns)
    m.linear_acceleration = msgs.Vector3(x=float("nan"), y=0.0, z=9.81)
    items.append(("imu_nan_accel", m, "NaN acceleration"))
    m = _imu(stamp_ns)
    m.angular_velocity = msgs.Vector3(x=0.0, y=float("inf"), z=0.0)
    items.append(("imu_inf_gyro", m, "Inf angular rate"))
    m = _imu(stamp_ns)
    m.orientation = msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)
    m.orientation_covariance = np.zeros(9)
    items.append(("imu_zero_quaternion", m, "orientation claimed valid but zero"))
    m = _imu(stamp_ns - 10**9)
    items.append(("imu_time_backwards", m, "stamp 1 s in the past"))
    m = _imu(stamp_ns)
    m.linear_acceleration = msgs.Vector3(x=1e6, y=0.0, z=9.81)
    items.append(("imu_absurd_accel", m, "1e6 m/s^2"))
    m = _imu(stamp_ns)
    m.angular_velocity_covariance = np.array([-1.0] + [0.0] * 8)
    items.append(("imu_gyro_cov_unknown", m, "angular velocity covariance -1 (no data)"))
    m = _imu(stamp_ns)
    m.header = _overflowed_header(m.header)
    items.append(("imu_stamp_nanosec_overflow", m, "header stamp with nanosec >= 1e9"))
    return [HostileMessage(n, topic, T, msg, w) for n, msg, w in items]


def _fix(stamp_ns: int, status: int = 0, lat: float = 48.0, lon: float = 11.0,
         cov_type: int = 2) -> Any:
    return msgs.NavSatFix(
        header=msgs.make_header(stamp_ns, "gnss"),
        status=msgs.NavSatStatus(status=status, service=1),
        latitude=lat, longitude=lon, altitude=500.0,
        position_covariance=np.array([0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.04], float),
        position_covariance_type=cov_type)


def hostile_fixes(stamp_ns: int, topic: str = "/gnss/fix") -> list[HostileMessage]:
    T = "sensor_msgs/msg/NavSatFix"
    items = [
        ("fix_no_fix", _fix(stamp_ns, status=-1, lat=float("nan"), lon=float("nan")),
         "status NO_FIX"),
        ("fix_nan", _fix(stamp_ns, lat=float("nan")), "latitude NaN with status FIX"),
        ("fix_cov_unknown", _fix(stamp_ns, cov_type=0), "covariance type UNKNOWN"),
        ("fix_out_of_range", _fix(stamp_ns, lat=123.0), "latitude 123 degrees"),
        ("fix_time_backwards", _fix(stamp_ns - 5 * 10**9), "stamp 5 s in the past"),
    ]
    m = _fix(stamp_ns)
    m.position_covariance = np.array([-4.0, 0, 0, 0, 1, 0, 0, 0, 1], float)
    items.append(("fix_negative_cov", m, "negative variance"))
    return [HostileMessage(n, topic, T, msg, w) for n, msg, w in items]


def hostile_odometry(stamp_ns: int, topic: str = "/odom") -> list[HostileMessage]:
    from lidar_registration.msgs.convert import make_odometry

    T = "nav_msgs/msg/Odometry"
    items = []
    m = make_odometry(np.eye(4), stamp_ns, "odom", "base_link")
    m.header.frame_id = "wrong_frame"
    items.append(("odom_wrong_frame", m, "frame_id not the configured odom frame"))
    m = make_odometry(np.eye(4), stamp_ns, "odom", "not_base_link")
    items.append(("odom_wrong_child", m, "child_frame_id not base_link"))
    m = make_odometry(np.eye(4), stamp_ns, "odom", "base_link")
    m.pose.pose.orientation = msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)
    items.append(("odom_zero_quaternion", m, "zero quaternion"))
    m = make_odometry(np.eye(4), stamp_ns, "odom", "base_link",
                      twist_linear=np.array([np.nan, 0, 0]))
    items.append(("odom_nan_twist", m, "NaN velocity"))
    return [HostileMessage(n, topic, T, msg, w) for n, msg, w in items]


def hostile_corpus(stamp_ns: int) -> list[HostileMessage]:
    """All of the above (>= 30 items)."""
    return (hostile_clouds(stamp_ns) + hostile_imu(stamp_ns) + hostile_fixes(stamp_ns)
            + hostile_odometry(stamp_ns))


def inject_faults(bag: str | Path, out_path: str | Path,
                  make: Callable[[int], list[HostileMessage]] = hostile_corpus,
                  every_s: float = 1.0, topics: dict[str, str] | None = None,
                  duplicate_every: int = 0) -> dict[str, int]:
    """Copy ``bag`` to MCAP ``out_path`` with hostile messages inserted every ``every_s``
    seconds (cycling through the corpus) and, with ``duplicate_every`` = n, every n-th
    message of each topic written twice (duplicate stamps). ``topics`` maps the corpus'
    graph names to the bag's topic names. Returns ``{bag topic: injected count}``."""
    from lidar_registration.io.bags import BagReader, McapWriter

    topics = topics or {}
    reader = BagReader(bag)
    injected: dict[str, int] = {}
    seen: dict[str, int] = {}
    corpus_iter: Iterator[HostileMessage] | None = None
    next_ns: int | None = None
    with McapWriter(out_path) as writer:
        for bm in reader.messages():
            if next_ns is None:
                next_ns = bm.log_time_ns + int(every_s * 1e9)
            writer.write_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
            seen[bm.topic] = seen.get(bm.topic, 0) + 1
            if duplicate_every and seen[bm.topic] % duplicate_every == 0 \
                    and bm.topic != "/tf_static":
                writer.write_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
                injected[bm.topic] = injected.get(bm.topic, 0) + 1
            if bm.log_time_ns >= next_ns:
                if corpus_iter is None:
                    corpus_iter = iter(make(bm.log_time_ns))
                item = next(corpus_iter, None)
                if item is None:
                    corpus_iter = iter(make(bm.log_time_ns))
                    item = next(corpus_iter)
                topic = topics.get(item.topic, item.topic)
                try:
                    data = msgs.serialize(item.msg, item.typename)
                except Exception:  # noqa: BLE001 - unserialisable items are skipped
                    data = None
                if data is not None:
                    writer.write_raw(topic, item.typename, data, bm.log_time_ns)
                    injected[topic] = injected.get(topic, 0) + 1
                next_ns += int(every_s * 1e9)
    return injected
