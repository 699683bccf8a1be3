"""The rclpy-shaped Node API on the replay backend: parameters, names, QoS, logger,
TF buffer / broadcasters, diagnostics and teardown."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration import msgs
from lidar_registration.params import ParameterError
from lidar_registration.runtime import (
    ERROR,
    OK,
    WARN,
    Node,
    QoS,
    create_context,
    qos_compatible,
    resolve_topic,
    select_backend,
)
from lidar_registration.runtime.replay import ReplayContext

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
STRING = "std_msgs/msg/String"


def T(rotvec_deg=(0, 0, 0), xyz=(0, 0, 0)):
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    out[:3, 3] = xyz
    return out


def test_qos_presets_and_compatibility():
    d, sd, tl = QoS.default(), QoS.sensor_data(), QoS.transient_local()
    assert (d.reliability, d.durability, d.depth) == ("reliable", "volatile", 10)
    assert (sd.reliability, sd.durability, sd.depth) == ("best_effort", "volatile", 5)
    assert (tl.reliability, tl.durability, tl.depth) == ("reliable", "transient_local", 1)
    assert qos_compatible(d, sd)[0] and qos_compatible(tl, d)[0] and qos_compatible(tl, tl)[0]
    ok, reason = qos_compatible(sd, d)
    assert not ok and "RELIABILITY" in reason
    ok, reason = qos_compatible(d, tl)
    assert not ok and "DURABILITY" in reason


def test_topic_resolution_and_remapping():
    assert resolve_topic("points", "/") == "/points"
    assert resolve_topic("points", "/car") == "/car/points"
    assert resolve_topic("/tf", "/car") == "/tf"
    assert resolve_topic("points", "/car", {"points": "/velodyne_points"}) == "/velodyne_points"
    assert resolve_topic("points", "/car", {"/car/points": "lidar"}) == "/car/lidar"
    with pytest.raises(ValueError):
        resolve_topic("~/private")


def test_node_namespace_and_remapped_subscription_receive():
    ctx = ReplayContext(start_ns=T0)
    got = []
    node = Node("n", context=ctx, namespace="car", remappings={"points": "/velodyne_points"},
                diagnostics_period_s=0)
    node.create_subscription(STRING, "points", lambda m: got.append(("points", m.data)),
                             QoS.default())
    node.create_subscription(STRING, "imu", lambda m: got.append(("imu", m.data)),
                             QoS.default())
    pub = node.create_publisher(STRING, "status", QoS.default())
    assert node.get_namespace() == "/car" and pub.topic_name == "/car/status"
    ctx.inject("/velodyne_points", STRING, msgs.String(data="a"), T0)
    ctx.inject("/points", STRING, msgs.String(data="nobody"), T0 + 1)
    ctx.inject("/car/imu", STRING, msgs.String(data="b"), T0 + 2)
    assert got == [("points", "a"), ("imu", "b")]
    # accounting is keyed by the topic as the node wrote it
    assert set(node.inputs.as_dict()) == {"points", "imu"}


def test_parameters():
    ctx = ReplayContext()
    node = Node("n", context=ctx, parameter_overrides={"rate": 5.0}, diagnostics_period_s=0)
    assert node.declare_parameter("rate", 1.0).value == 5.0
    assert node.declare_parameter("name", "x").value == "x"
    assert node.get_parameter("rate").value == 5.0 and node.has_parameter("name")
    assert node.get_parameter("use_sim_time").value is False
    with pytest.raises(ParameterError):
        node.get_parameter("missing")
    assert ctx.use_sim_time  # replay is always sim time


def test_clock_is_bag_time():
    ctx = ReplayContext()
    node = Node("n", context=ctx, diagnostics_period_s=0)
    seen = []
    node.create_subscription(STRING, "/a", lambda m: seen.append(node.get_clock().now_ns()),
                             QoS.default())
    ctx.inject("/a", STRING, msgs.String(data=""), T0 + 123)
    assert seen == [T0 + 123] and node.get_clock().now_ns() == T0 + 123


def test_publisher_type_is_checked():
    ctx = ReplayContext()
    node = Node("n", context=ctx, diagnostics_period_s=0)
    pub = node.create_publisher(STRING, "/a", QoS.default())
    with pytest.raises(TypeError):
        pub.publish(msgs.Bool(data=True))
    with pytest.raises(KeyError):
        node.create_publisher("no_pkg/msg/Nothing", "/b", QoS.default())


def test_logger_levels_and_throttle(caplog):
    ctx = ReplayContext()
    node = Node("talky", context=ctx, diagnostics_period_s=0)
    log = node.get_logger()
    with caplog.at_level(logging.DEBUG, logger="lidar_registration"):
        for _ in range(5):
            log.warning("again", throttle_duration_sec=60.0)
        log.info("i")
        log.error("e")
        log.debug("d")
    msgs_ = [(r.levelno, r.getMessage()) for r in caplog.records if r.name.endswith("talky")]
    assert msgs_ == [(logging.WARNING, "again"), (logging.INFO, "i"), (logging.ERROR, "e"),
                     (logging.DEBUG, "d")]


def test_static_and_dynamic_tf_with_chains_and_interpolation():
    ctx = ReplayContext(start_ns=T0)
    talker = Node("talker", context=ctx, diagnostics_period_s=0)
    T_base_lidar = T((0.0, 0.0, 90.0), (0.45, -0.2, 0.75))
    talker.static_tf_broadcaster().send(T_base_lidar, "base_link", "lidar", T0)
    talker.static_tf_broadcaster().send(T((0, 0, 0), (0, 0, 1.1)), "base_link", "gnss", T0)
    # a listener created after the static transforms were sent still gets them (latched)
    listener = Node("listener", context=ctx, diagnostics_period_s=0)
    buf = listener.tf_buffer()
    tf = talker.tf_broadcaster()
    T_map_odom = T((0, 0, 10), (100.0, 50.0, 0.0))
    tf.send(T_map_odom, "map", "odom", T0)
    tf.send(T_map_odom, "map", "odom", T0 + 1000 * MS)
    tf.send(T((0, 0, 0), (0, 0, 0)), "odom", "base_link", T0)
    tf.send(T((0, 0, 90), (10.0, 0, 0)), "odom", "base_link", T0 + 1000 * MS)
    ctx.spin_until(T0 + 1000 * MS)
    np.testing.assert_allclose(buf.lookup("base_link", "lidar"), T_base_lidar, atol=1e-12)
    np.testing.assert_allclose(buf.lookup("lidar", "base_link"), np.linalg.inv(T_base_lidar),
                               atol=1e-12)
    np.testing.assert_allclose(buf.lookup("lidar", "gnss")[:3, 3],
                               np.linalg.inv(T_base_lidar)[:3, :3] @ [0, 0, 1.1]
                               + np.linalg.inv(T_base_lidar)[:3, 3], atol=1e-12)
    # half way between the two odom->base_link stamps: slerp + lerp
    mid = buf.lookup("odom", "base_link", T0 + 500 * MS)
    np.testing.assert_allclose(mid, T((0, 0, 45), (5.0, 0, 0)), atol=1e-9)
    # the chain map -> odom -> base_link -> lidar at that time
    chain = buf.lookup("map", "lidar", T0 + 500 * MS)
    np.testing.assert_allclose(chain, T_map_odom @ T((0, 0, 45), (5.0, 0, 0)) @ T_base_lidar,
                               atol=1e-9)
    assert buf.lookup("odom", "base_link", T0 + 2000 * MS) is None  # beyond the buffer
    assert buf.lookup("odom", "base_link", T0 - 1) is None  # before it
    assert buf.lookup("map", "nowhere") is None
    np.testing.assert_allclose(buf.lookup("odom", "base_link"), T((0, 0, 90), (10, 0, 0)),
                               atol=1e-12)  # latest
    assert {"map", "odom", "base_link", "lidar", "gnss"} <= buf.frames()


def test_tf_static_from_a_bag_reaches_a_tf_buffer():
    ctx = ReplayContext()
    node = Node("n", context=ctx, diagnostics_period_s=0)
    buf = node.tf_buffer()
    from lidar_registration.msgs.convert import make_tf_message, make_transform_stamped

    T_bl = T((1, 2, 3), (0.1, 0.2, 0.3))
    tfm = make_tf_message([make_transform_stamped(T_bl, "base_link", "lidar", T0)])
    ctx.inject("/tf_static", "tf2_msgs/msg/TFMessage", tfm, T0)
    np.testing.assert_allclose(buf.lookup("base_link", "lidar"), T_bl, atol=1e-12)
    # TF callbacks are internal: not counted as node inputs
    assert node.inputs.as_dict() == {}


class Counting(Node):
    def __init__(self, **kw):
        super().__init__("counting", **kw)
        self.create_subscription(STRING, "in", self.on_in, QoS.default())

    def on_in(self, msg):
        if msg.data == "bad":
            self.inputs.rejected("in", "bad_input", "it said bad")
        else:
            self.diagnostics.set("last", msg.data)

    def update_diagnostics(self):
        self.diagnostics.set("refreshed_at_ns", self.get_clock().now_ns())


def test_diagnostics_are_published_once_a_second_with_input_counts():
    ctx = ReplayContext()
    node = Counting(context=ctx)
    diags = []
    watcher = Node("watcher", context=ctx, diagnostics_period_s=0)
    watcher.create_subscription("diagnostic_msgs/msg/DiagnosticArray", "/diagnostics",
                                lambda m: diags.append(m), QoS.default())
    for k in range(25):  # 2.4 s at 10 Hz
        ctx.inject("/in", STRING, msgs.String(data="bad" if k == 15 else f"m{k}"),
                   T0 + k * 100 * MS)
    assert [msgs.stamp_to_ns(d.header.stamp) for d in diags] == [T0 + 1000 * MS,
                                                                  T0 + 2000 * MS]
    first, second = (dict((kv.key, kv.value) for kv in d.status[0].values) for d in diags)
    assert diags[0].status[0].name == "counting" and diags[0].status[0].level == OK
    assert first["input in received"] == "10" and first["last"] == "m9"
    assert first["refreshed_at_ns"] == str(T0 + 1000 * MS)
    assert second["input in rejected bad_input"] == "1"
    assert diags[1].status[0].level == WARN and "bad_input" in diags[1].status[0].message
    node.diagnostics.level(ERROR, "broken")
    node.publish_diagnostics()
    assert diags[-1].status[0].level == ERROR and diags[-1].status[0].message == "broken"


def test_destroy_node_stops_delivery_and_timers():
    ctx = ReplayContext(start_ns=T0)
    node = Node("n", context=ctx, diagnostics_period_s=0)
    got, ticks = [], []
    node.create_subscription(STRING, "/a", lambda m: got.append(m.data), QoS.default())
    node.create_timer(0.1, lambda: ticks.append(1))
    ctx.inject("/a", STRING, msgs.String(data="1"), T0 + 150 * MS)
    node.destroy_node()
    ctx.inject("/a", STRING, msgs.String(data="2"), T0 + 500 * MS)
    assert got == ["1"] and len(ticks) == 1
    assert node not in ctx.nodes


def test_backend_selection(monkeypatch):
    monkeypatch.setenv("LIDAR_REGISTRATION_BACKEND", "replay")
    assert select_backend() == "replay"
    assert isinstance(create_context(), ReplayContext)
    assert select_backend("dds") == "dds"
    with pytest.raises(ValueError):
        select_backend("zmq")
    monkeypatch.delenv("LIDAR_REGISTRATION_BACKEND")
    assert select_backend() in ("rclpy", "dds")


def test_any_callable_can_be_a_callback():
    import functools

    ctx = ReplayContext(start_ns=T0)
    node = Node("n", context=ctx, diagnostics_period_s=0)
    got = []

    def cb(tag, msg):
        got.append((tag, msg.data))

    node.create_subscription(STRING, "/tf", functools.partial(cb, "p"), QoS.default())
    node.create_subscription(STRING, "/a", functools.partial(cb, "q"), QoS.default())
    ctx.inject("/a", STRING, msgs.String(data="x"), T0)
    assert got == [("q", "x")] and node.inputs.as_dict()["/a"]["used"] == 1


def test_exception_after_settling_is_counted_not_hidden():
    from lidar_registration import msgs as _msgs
    from lidar_registration.runtime import Node, QoS
    from lidar_registration.runtime.replay import ReplayContext

    ctx = ReplayContext()

    class Late(Node):
        def __init__(self, **kw):
            super().__init__("late", **kw)
            self.seen = []
            self.create_subscription("std_msgs/msg/String", "/s", self.cb, QoS.default())

        def cb(self, msg):
            self.inputs.used("/s")
            self.seen.append(msg.data)
            if msg.data == "bad":
                raise RuntimeError("after settling")

    node = Late(context=ctx)
    for i, text in enumerate(["ok", "bad", "ok2"]):
        ctx.inject("/s", "std_msgs/msg/String", _msgs.String(data=text), 10**9 + i)
    acc = node.inputs.as_dict()["/s"]
    assert node.seen == ["ok", "bad", "ok2"]
    assert acc["used"] == 3 and acc["callback_errors"] == 1 and node.inputs.balanced()
    values = {kv.key: kv.value for kv in node.diagnostics.status_message().values}
    assert values["input /s callback errors"] == "1"


def test_header_check_duplicates_and_malformed_stamps():
    """The runtime's pre-check: a re-sent cloud is a duplicate; a different cloud with the
    same stamp (drivers that stamp sweeps alike) is not; nanosec >= 1e9 is bad_stamp."""
    from collections import deque

    from lidar_registration.faults import velodyne_cloud
    from lidar_registration.runtime.node import RECENT_STAMPS, _header_problem

    recent: deque = deque(maxlen=RECENT_STAMPS)
    a = velodyne_cloud(10**18, seed=1)
    b = velodyne_cloud(10**18, seed=2)  # same stamp and frame, other points
    assert _header_problem(a, recent) is None
    assert _header_problem(b, recent) is None
    assert _header_problem(a, recent)[0] == "duplicate_stamp"
    assert _header_problem(velodyne_cloud(10**18 + 1, seed=1), recent) is None
    bad = velodyne_cloud(10**18 + 2)
    bad.header.stamp.nanosec = 1_500_000_000
    assert _header_problem(bad, recent)[0] == "bad_stamp"
