"""Property-based fuzzing of every node's input handlers (hypothesis).

Random PointCloud2 layouts and bytes (mostly decodable xyz layouts with random bit
patterns: NaN, Inf, 1e38, denormals; plus arbitrary layouts), random Imu / NavSatFix /
Odometry field values (NaN, Inf, huge, negative and out-of-range stamps), each delivered
through ``ReplayContext.inject`` into a warmed-up node between good messages
(hostile_harness). Properties: no exception escapes the executor, the message is not
counted as ``exception`` (that means a missing check; the ones found, F1-F5 in
docs/RELIABILITY.md, are fixed), it is
settled (used or rejected, not held for ever), every rejection reason is a short code
shown on /diagnostics, and the node still uses the next good cloud. Bounded examples
and a deadline catch hangs.
"""

from __future__ import annotations

import sys
from datetime import timedelta
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hostile_harness as hh  # noqa: E402

from lidar_registration import msgs  # noqa: E402

# no shrinking: the nodes under test keep state across examples (a warmed-up harness), so a
# replayed example does not meet the same state; the failing example is printed instead
FUZZ = settings(max_examples=15, deadline=timedelta(seconds=8), derandomize=True,
                database=None, phases=[Phase.explicit, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, 1e6, -1e6, 9.81]))
#: header stamps: around the stream's time, far past/future, 0, negative seconds
stamp_offsets = st.one_of(st.integers(-2 * 10**9, 2 * 10**9),
                          st.sampled_from(["zero", "negative", "far_future", "nsec_overflow"]))

_HARNESS: dict[str, hh.Harness] = {}


def harness(name: str) -> hh.Harness:
    h = _HARNESS.get(name)
    if h is None or h.now_ns - hh.T0_NS > 100e9:  # fresh node, stream not exhausted
        h = hh.Harness(name)
        h.warm_up()
        _HARNESS[name] = h
    return h


def _stamp(h: hh.Harness, off) -> object:
    Time = msgs.get_type("builtin_interfaces/msg/Time")
    base = h.now_ns + 4_500_000
    if off == "zero":
        return Time(sec=0, nanosec=0)
    if off == "negative":
        return Time(sec=-5, nanosec=0)
    if off == "far_future":
        return Time(sec=2**31 - 1, nanosec=999_999_999)
    if off == "nsec_overflow":  # nanosec >= 1e9: not normalised by the sender
        return Time(sec=int(base // 10**9), nanosec=4_000_000_000)
    return msgs.ns_to_stamp(max(base + off, 0))


def _header(h, off, frame):
    Header = msgs.get_type("std_msgs/msg/Header")
    return Header(stamp=_stamp(h, off), frame_id=frame)


SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
NAMES = ["x", "y", "z", "intensity", "ring", "t", "time", "timestamp", "time_stamp",
         "offset_time", "", "é"]


@st.composite
def clouds(draw):
    """Mostly decodable xyz layouts with random bytes; sometimes an arbitrary layout."""
    width = draw(st.integers(0, 300))
    height = draw(st.sampled_from([1, 1, 1, 2, 16]))
    if draw(st.integers(0, 9)) < 7:
        xyz_type = draw(st.sampled_from([7, 7, 7, 8]))
        fields, off = [], 0
        for c in "xyz":
            fields.append(msgs.PointField(name=c, offset=off, datatype=xyz_type, count=1))
            off += SIZE[xyz_type]
        for _ in range(draw(st.integers(0, 3))):
            dt = draw(st.integers(1, 8))
            name = draw(st.sampled_from(NAMES[3:10]))
            if any(f.name == name for f in fields):
                continue
            fields.append(msgs.PointField(name=name, offset=off, datatype=dt, count=1))
            off += SIZE[dt]
        point_step = off + draw(st.integers(0, 4))
    else:
        fields = draw(st.lists(st.builds(
            lambda n, o, d, c: msgs.PointField(name=n, offset=o, datatype=d, count=c),
            st.sampled_from(NAMES), st.integers(0, 40), st.integers(0, 10),
            st.integers(0, 3)), max_size=6))
        point_step = draw(st.integers(0, 48))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 0, 3]))
    n = row_step * height
    if draw(st.integers(0, 9)) == 0:
        n = draw(st.integers(0, max(n * 2, 8)))
    data = np.frombuffer(draw(st.binary(min_size=min(n, 2000), max_size=min(n, 2000)))
                         * (n // 2000 if n > 2000 else 1), np.uint8)
    data = np.resize(data, n) if n else np.zeros(0, np.uint8)
    frame = draw(st.sampled_from(["lidar", "", "map", "other"]))
    return (draw(stamp_offsets), frame, dict(height=height, width=width, fields=fields,
                                             is_bigendian=draw(st.booleans()),
                                             point_step=point_step, row_step=row_step,
                                             data=data, is_dense=draw(st.booleans())))


def _vec(draw):
    return msgs.Vector3(x=draw(floats), y=draw(floats), z=draw(floats))


@st.composite
def imus(draw):
    q = msgs.Quaternion(x=draw(floats), y=draw(floats), z=draw(floats), w=draw(floats))
    cov = st.lists(floats, min_size=9, max_size=9).map(lambda v: np.array(v, float))
    return (draw(stamp_offsets), draw(st.sampled_from(["base_link", "imu", ""])),
            dict(orientation=q, orientation_covariance=draw(cov), angular_velocity=_vec(draw),
                 angular_velocity_covariance=draw(cov), linear_acceleration=_vec(draw),
                 linear_acceleration_covariance=draw(cov)))


@st.composite
def fixes(draw):
    cov = st.lists(floats, min_size=9, max_size=9).map(lambda v: np.array(v, float))
    return (draw(stamp_offsets), draw(st.sampled_from(["gnss", ""])),
            dict(status=msgs.NavSatStatus(status=draw(st.integers(-128, 127)),
                                          service=draw(st.integers(0, 65535))),
                 latitude=draw(floats), longitude=draw(floats), altitude=draw(floats),
                 position_covariance=draw(cov),
                 position_covariance_type=draw(st.integers(0, 255))))


@st.composite
def odometries(draw):
    return dict(off=draw(stamp_offsets), frame=draw(st.sampled_from(["odom", "map", "x", ""])),
                child=draw(st.sampled_from(["base_link", "", "y"])),
                pos=[draw(floats) for _ in range(3)],
                quat=[draw(floats) for _ in range(3)] + [draw(st.one_of(floats, st.just(1.0)))],
                cov=draw(st.lists(floats, min_size=36, max_size=36)),
                lin=_vec(draw), ang=_vec(draw))


def _odometry(h, d):
    from lidar_registration.msgs.convert import make_odometry

    m = make_odometry(np.eye(4), h.now_ns, d["frame"], d["child"])
    m.header.stamp = _stamp(h, d["off"])
    m.pose.pose.position = msgs.Point(x=d["pos"][0], y=d["pos"][1], z=d["pos"][2])
    m.pose.pose.orientation = msgs.Quaternion(x=d["quat"][0], y=d["quat"][1],
                                              z=d["quat"][2], w=d["quat"][3])
    m.pose.covariance = np.array(d["cov"], float)
    m.twist.twist.linear = d["lin"]
    m.twist.twist.angular = d["ang"]
    return m


def _check(name: str, kind: str, msg) -> None:
    h = harness(name)
    topic = h.subs[kind]
    typename = {"cloud": hh.CLOUD, "imu": hh.IMU, "fix": hh.FIX, "odom": hh.ODOM}[kind]
    h.align(kind)
    out = h.deliver(topic, typename, msg, window_s=0.25, t_log=h.now_ns + 4_500_000,
                    settle_s=2.5)
    history = getattr(h, "history", [])
    h.history = history + [f"{kind}: {out.result} {out.reasons} {_describe(msg)[:160]}"]
    cloud_key = h.subs["cloud"].lstrip("/")
    good_cloud_used = out.good_used if kind == "cloud" else None
    if not out.clean or out.result == "pending":
        _HARNESS.pop(name, None)  # the next example gets a fresh node
    if out.result == "pending" and msgs.stamp_to_ns(msg.header.stamp) > h.now_ns:
        return  # stamped ahead of the stream: held until data time reaches it (bounded
        # by the end of the run, see test_every_message_accounted_after_the_corpus)
    assert "exception" not in out.reasons, f"{name} lacks a check: {out.detail}"
    for topic_rej in out.other_rejections.values():
        assert "exception" not in topic_rej, out.other_rejections
    assert out.result != "pending", (f"held for {out.settle_s} s without a decision: "
                                     f"{_describe(msg)}; after " + "\n".join(history))
    for reason in out.reasons:
        assert reason == reason.lower() and " " not in reason and reason
        assert f"input {out.topic} rejected {reason}" in out.diag_keys
    if good_cloud_used is not None:
        assert good_cloud_used >= 1, f"no good cloud used after a bad one on {cloud_key}"


def _describe(msg) -> str:
    if hasattr(msg, "fields"):
        fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
        return (f"{msg.width}x{msg.height} step {msg.point_step}/{msg.row_step} "
                f"{len(msg.data)} B big-endian {msg.is_bigendian} fields {fields}"
                f" stamp {msg.header.stamp} frame {msg.header.frame_id!r}")
    return repr(msg)[:400]


def _cloud_msg(h, draw_tuple):
    off, frame, kw = draw_tuple
    return msgs.PointCloud2(header=_header(h, off, frame), **kw)


@FUZZ
@given(data=st.data())
def test_fuzz_clouds_every_node(data):
    for name in hh.NODES:
        h = harness(name)
        _check(name, "cloud", _cloud_msg(h, data.draw(clouds(), label=name)))


@FUZZ
@given(data=st.data())
def test_fuzz_imu(data):
    for name in ("georeference", "motion_correction"):
        off, frame, kw = data.draw(imus(), label=name)
        h = harness(name)
        _check(name, "imu", msgs.Imu(header=_header(h, off, frame), **kw))


@FUZZ
@given(data=st.data())
def test_fuzz_navsatfix(data):
    off, frame, kw = data.draw(fixes())
    h = harness("georeference")
    _check("georeference", "fix", msgs.NavSatFix(header=_header(h, off, frame), **kw))


@FUZZ
@given(data=st.data())
def test_fuzz_odometry_every_node(data):
    for name in hh.NODES:
        d = data.draw(odometries(), label=name)
        h = harness(name)
        h.align("odom")
        _check(name, "odom", _odometry(h, d))
