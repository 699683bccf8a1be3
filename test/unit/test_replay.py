"""The replay executor: log-time order, bag clock, timers, routing, QoS, recording,
determinism and input accounting."""

from __future__ import annotations

import logging

import pytest

from lidar_registration import msgs
from lidar_registration.io.bags import BagMessage, BagReader, McapWriter
from lidar_registration.runtime import Node, QoS
from lidar_registration.runtime.replay import ReplayContext

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
STRING = "std_msgs/msg/String"


def s(text: str):
    return msgs.String(data=text)


def bag_messages(spec):
    """BagMessages from [(topic, text, t_ns)] (in the given order)."""
    return [BagMessage(topic, STRING, t, msgs.serialize(s(text))) for topic, text, t in spec]


class Logger(Node):
    """Subscribes to topics and logs (topic, text, clock)."""

    def __init__(self, name, topics, qos=None, **kw):
        super().__init__(name, diagnostics_period_s=0, **kw)
        self.log = []
        for t in topics:
            self.create_subscription(STRING, t, self._cb(t), qos or QoS.default())

    def _cb(self, topic):
        def cb(msg):
            self.log.append((topic, msg.data, self.get_clock().now_ns()))
        return cb


def test_bag_messages_are_delivered_in_log_time_order_on_bag_clock(tmp_path):
    path = tmp_path / "in.mcap"
    spec = [("/a", f"a{i}", T0 + i * 30 * MS) for i in range(6)] + \
           [("/b", f"b{i}", T0 + i * 20 * MS + 1) for i in range(8)]
    with McapWriter(path) as w:  # written topic by topic, not in time order
        for topic, text, t in spec:
            w.write(topic, s(text), t)
    ctx = ReplayContext()
    node = Logger("log", ["/a", "/b"], context=ctx)
    stats = ctx.play(BagReader(path).messages())
    want = sorted(spec, key=lambda x: x[2])
    assert node.log == want  # order, and the clock is the message's log time
    assert stats.bag_messages == 14 and stats.delivered == 14
    assert stats.start_ns == T0 and stats.end_ns == want[-1][2]
    assert ctx.now_ns() == want[-1][2]


def test_timers_fire_on_bag_time_before_messages_due_later():
    ctx = ReplayContext()
    events = []
    node = Node("n", context=ctx, diagnostics_period_s=0)
    node.create_subscription(STRING, "/a", lambda m: events.append(("msg", ctx.now_ns())),
                             QoS.default())
    node.create_timer(0.1, lambda: events.append(("timer", ctx.now_ns())))
    ctx.play(bag_messages([("/a", f"m{i}", T0 + i * 50 * MS) for i in range(21)]))  # 1.0 s
    fired = [t for kind, t in events if kind == "timer"]
    assert fired == [T0 + k * 100 * MS for k in range(1, 11)]
    # a timer due at t fires before the message at t; the first message starts the clock
    assert events[:4] == [("msg", T0), ("msg", T0 + 50 * MS), ("timer", T0 + 100 * MS),
                          ("msg", T0 + 100 * MS)]
    ctx.spin_until(T0 + 1_250 * MS)
    fired = [t for kind, t in events if kind == "timer"]
    assert fired[-2:] == [T0 + 1_100 * MS, T0 + 1_200 * MS]
    assert ctx.now_ns() == T0 + 1_250 * MS


def test_cancelled_timer_stops():
    ctx = ReplayContext(start_ns=T0)
    fired = []
    handle = {}

    def cb():
        fired.append(ctx.now_ns())
        if len(fired) == 3:
            handle["t"].cancel()

    node = Node("n", context=ctx, diagnostics_period_s=0)
    handle["t"] = node.create_timer(0.01, cb)
    ctx.spin_until(T0 + 100 * MS)
    assert fired == [T0 + 10 * MS, T0 + 20 * MS, T0 + 30 * MS]


class Relay(Node):
    """Republishes every input twice on ``out`` as '<text>/1', '<text>/2'."""

    def __init__(self, name, src, dst, copies=2, **kw):
        super().__init__(name, diagnostics_period_s=0, **kw)
        self.pub = self.create_publisher(STRING, dst, QoS.default())
        self.copies = copies
        self.create_subscription(STRING, src, self.on_msg, QoS.default())

    def on_msg(self, msg):
        for k in range(1, self.copies + 1):
            self.pub.publish(s(f"{msg.data}/{k}"))


def test_routing_between_nodes_is_fifo_and_completes_before_the_next_bag_message():
    ctx = ReplayContext()
    Relay("a", "/in", "/mid", copies=2, context=ctx)
    Relay("b", "/mid", "/out", copies=1, context=ctx)
    sink = Logger("sink", ["/in", "/mid", "/out"], context=ctx)
    ctx.play(bag_messages([("/in", "x", T0), ("/in", "y", T0 + MS)]))
    got = [(topic, text) for topic, text, _ in sink.log]
    assert got == [("/in", "x"), ("/mid", "x/1"), ("/mid", "x/2"), ("/out", "x/1/1"),
                   ("/out", "x/2/1"),
                   ("/in", "y"), ("/mid", "y/1"), ("/mid", "y/2"), ("/out", "y/1/1"),
                   ("/out", "y/2/1")]
    # derived messages are delivered at the time of the message that caused them
    assert [t for _, _, t in sink.log] == [T0] * 5 + [T0 + MS] * 5


def test_publications_from_a_timer_are_queued_fifo_too():
    ctx = ReplayContext(start_ns=T0)
    ticker = Node("ticker", context=ctx, diagnostics_period_s=0)
    pub = ticker.create_publisher(STRING, "/tick", QoS.default())

    def tick():
        pub.publish(s("t1"))
        pub.publish(s("t2"))

    ticker.create_timer(0.5, tick)
    Relay("echo", "/tick", "/echo", copies=1, context=ctx)
    sink = Logger("sink", ["/tick", "/echo"], context=ctx)
    ctx.spin_until(T0 + 500 * MS)
    assert [(t, x) for t, x, _ in sink.log] == [("/tick", "t1"), ("/tick", "t2"),
                                               ("/echo", "t1/1"), ("/echo", "t2/1")]


def test_qos_incompatible_best_effort_to_reliable_is_not_delivered_and_warns(caplog):
    ctx = ReplayContext(start_ns=T0)
    talker = Node("talker", context=ctx, diagnostics_period_s=0)
    pub = talker.create_publisher(STRING, "/x", QoS.sensor_data())
    strict = Logger("strict", ["/x"], qos=QoS.default(), context=ctx)
    lenient = Logger("lenient", ["/x"], qos=QoS.sensor_data(), context=ctx)
    with caplog.at_level(logging.WARNING):
        pub.publish(s("one"))
        pub.publish(s("two"))
    assert strict.log == []
    assert [x for _, x, _ in lenient.log] == ["one", "two"]
    warnings = [r for r in caplog.records if "incompatible QoS" in r.getMessage()]
    assert len(warnings) == 1  # once per (topic, subscriber)
    assert "RELIABILITY" in warnings[0].getMessage() and "strict" in warnings[0].getMessage()
    # a reliable publisher reaches a best-effort subscription
    pub2 = talker.create_publisher(STRING, "/y", QoS.default())
    be = Logger("be", ["/y"], qos=QoS.sensor_data(), context=ctx)
    pub2.publish(s("z"))
    assert [x for _, x, _ in be.log] == ["z"]


def test_transient_local_late_subscriber_gets_the_latched_messages():
    ctx = ReplayContext(start_ns=T0)
    mapper = Node("mapper", context=ctx, diagnostics_period_s=0)
    pub = mapper.create_publisher(STRING, "/map", QoS.transient_local(depth=2))
    for k in range(3):
        pub.publish(s(f"map{k}"))
    late = Logger("late", ["/map"], qos=QoS.transient_local(), context=ctx)
    volatile = Logger("volatile", ["/map"], qos=QoS.default(), context=ctx)
    ctx.spin_until(T0 + MS)
    assert [x for _, x, _ in late.log] == ["map1", "map2"]  # the last `depth` messages
    assert volatile.log == []  # a volatile subscription gets nothing from the past
    pub.publish(s("map3"))
    assert [x for _, x, _ in late.log][-1] == "map3" and volatile.log[-1][1] == "map3"


def test_late_subscription_in_a_node_constructor_is_delivered_after_construction():
    """A latched message must not reach a callback while its node is half-built."""
    ctx = ReplayContext(start_ns=T0)
    mapper = Node("mapper", context=ctx, diagnostics_period_s=0)
    mapper.create_publisher(STRING, "/map", QoS.transient_local()).publish(s("m"))

    class Late(Node):
        def __init__(self, **kw):
            super().__init__("late", diagnostics_period_s=0, **kw)
            self.create_subscription(STRING, "/map", self.on_map, QoS.transient_local())
            self.maps = []  # set after the subscription, as node code often does

        def on_map(self, msg):
            self.maps.append(msg.data)

    late = Late(context=ctx)
    ctx.spin_until(T0 + MS)
    assert late.maps == ["m"]
    assert late.inputs.as_dict()["/map"]["used"] == 1


def _pipeline(record_path):
    ctx = ReplayContext(record_path=record_path)
    Relay("a", "/in", "/mid", copies=2, context=ctx)

    class Stamper(Node):
        def __init__(self, **kw):
            super().__init__("stamper", **kw)  # with diagnostics at 1 Hz
            self.pub = self.create_publisher(STRING, "/stamped", QoS.default())
            self.create_subscription(STRING, "/mid", self.on_mid, QoS.default())

        def on_mid(self, msg):
            self.pub.publish(s(f"{msg.data}@{self.get_clock().now_ns()}"))

    Stamper(context=ctx)
    spec = [("/in", f"m{i}", T0 + i * 100 * MS) for i in range(30)] + \
           [("/other", f"o{i}", T0 + i * 250 * MS + 7) for i in range(12)]
    stats = ctx.play(sorted(bag_messages(spec), key=lambda m: m.log_time_ns))
    ctx.close()
    return spec, stats


def test_recording_every_topic(tmp_path):
    out = tmp_path / "out.mcap"
    spec, stats = _pipeline(out)
    reader = BagReader(out)
    counts = {k: v.count for k, v in reader.topics().items()}
    assert counts["/in"] == 30 and counts["/other"] == 12  # inputs, even unsubscribed ones
    assert counts["/mid"] == 60 and counts["/stamped"] == 60
    assert counts["/diagnostics"] == 2  # 2.9 s of bag time at 1 Hz
    recorded = list(reader.messages())
    # inputs are recorded as their original bytes, at their log times
    by_input = {(m.log_time_ns, m.message().data) for m in recorded if m.topic == "/in"}
    assert by_input == {(t, text) for topic, text, t in spec if topic == "/in"}
    # outputs at the bag time they were published
    stamped = [m for m in recorded if m.topic == "/stamped"]
    for m in stamped:
        text = m.message().data
        assert text.endswith(f"@{m.log_time_ns}")
    diag = next(m for m in recorded if m.topic == "/diagnostics").message()
    assert diag.status[0].name == "stamper"
    assert stats.published == 60 + 60 + 2


def test_replay_is_deterministic(tmp_path):
    _pipeline(tmp_path / "one.mcap")
    _pipeline(tmp_path / "two.mcap")
    one, two = (tmp_path / "one.mcap").read_bytes(), (tmp_path / "two.mcap").read_bytes()
    assert len(one) > 1000 and one == two


class Picky(Node):
    """Uses even numbers, rejects odd ones, raises on multiples of 5, defers 'hold'."""

    def __init__(self, **kw):
        super().__init__("picky", diagnostics_period_s=0, **kw)
        self.seen = []
        self.create_subscription(STRING, "/n", self.on_n, QoS.default())
        self.create_subscription(STRING, "/flush", self.on_flush, QoS.default())
        self.held = 0

    def on_n(self, msg):
        self.seen.append(msg.data)
        if msg.data == "hold":
            self.held += 1
            self.inputs.deferred("/n")
            return
        k = int(msg.data)
        if k % 5 == 0:
            raise RuntimeError(f"boom {k}")
        if k % 2:
            self.inputs.rejected("/n", "odd", f"{k} is odd")
        else:
            self.inputs.used("/n")

    def on_flush(self, msg):
        for _ in range(self.held):
            self.inputs.used("/n")  # resolves the held messages
        self.held = 0


def test_input_accounting_and_exceptions(caplog):
    ctx = ReplayContext()
    node = Picky(context=ctx)
    spec = [("/n", str(k), T0 + k * MS) for k in range(1, 13)]
    spec += [("/n", "hold", T0 + 20 * MS), ("/n", "hold", T0 + 21 * MS)]
    with caplog.at_level(logging.ERROR):
        ctx.play(bag_messages(spec))
    acc = node.inputs.as_dict()["/n"]
    # 1..12: exceptions at 5, 10; odd rejections 1 3 7 9 11; used 2 4 6 8 12
    assert node.seen[-3:] == ["12", "hold", "hold"]  # processing went on after the raise
    assert acc["received"] == 14 and acc["used"] == 5 and acc["pending"] == 2
    assert acc["rejected_by_reason"] == {"exception": 2, "odd": 5} and acc["rejected"] == 7
    assert acc["received"] == acc["used"] + acc["rejected"] + acc["pending"]
    assert node.inputs.balanced()
    assert any("boom 5" in r.getMessage() for r in caplog.records)
    ctx.play(bag_messages([("/flush", "", T0 + 30 * MS)]))
    acc = node.inputs.as_dict()["/n"]
    assert acc["pending"] == 0 and acc["used"] == 7 and node.inputs.balanced()
    assert node.inputs.as_dict()["/flush"] == {"received": 1, "used": 1, "rejected": 0,
                                               "rejected_by_reason": {}, "pending": 0,
                                               "callback_errors": 0}


def test_undecodable_bag_message_is_counted_not_fatal():
    ctx = ReplayContext()
    node = Logger("log", ["/a"], context=ctx)
    bad = BagMessage("/a", STRING, T0, b"\x00\x01\x00\x00\xff\xff\xff\x7f")
    ctx.play([bad] + bag_messages([("/a", "ok", T0 + MS)]))
    assert [x for _, x, _ in node.log] == ["ok"]
    assert ctx.stats.by_topic.get("/a (undecodable)") == 1


def test_backwards_log_time_keeps_the_clock_monotonic(caplog):
    ctx = ReplayContext()
    node = Logger("log", ["/a"], context=ctx)
    with caplog.at_level(logging.WARNING):
        ctx.play(bag_messages([("/a", "1", T0 + 10 * MS), ("/a", "2", T0 + 5 * MS)]))
    assert [t for _, _, t in node.log] == [T0 + 10 * MS, T0 + 10 * MS]
    assert any("backwards" in r.getMessage() for r in caplog.records)


def test_spin_is_refused_for_replay():
    with pytest.raises(RuntimeError):
        ReplayContext().spin()


def test_injected_message_objects_are_recorded_too(tmp_path):
    out = tmp_path / "inj.mcap"
    ctx = ReplayContext(record_path=out)
    Logger("log", ["/a"], context=ctx)
    ctx.inject("/a", STRING, s("direct"), T0)
    ctx.inject("/a", STRING, None, T0 + MS, raw=msgs.serialize(s("raw")))
    ctx.close()
    got = [(m.log_time_ns, m.message().data) for m in BagReader(out).messages()]
    assert got == [(T0, "direct"), (T0 + MS, "raw")]


def test_backdated_publications_happen_at_their_own_time(tmp_path):
    """A node's finalize publishing past results (offline smoothing): inside
    ``backdated`` the clock, its subscribers' callbacks and the recording are at the
    stamp; no timer fires; afterwards the clock is back; a future stamp leaves it."""
    out = tmp_path / "back.mcap"
    ctx = ReplayContext(record_path=out, start_ns=T0)
    src = Node("src", context=ctx, diagnostics_period_s=0)
    pub = src.create_publisher(STRING, "/late", QoS.default())
    Relay("relay", "/late", "/late2", copies=1, context=ctx)
    log = Logger("log", ["/late", "/late2"], context=ctx)
    fired = []
    src.create_timer(0.05, lambda: fired.append(ctx.now_ns()))
    ctx.spin_until(T0 + 120 * MS)
    assert fired == [T0 + 50 * MS, T0 + 100 * MS]
    for t in (T0 + 10 * MS, T0 + 60 * MS, T0 + 500 * MS):
        with ctx.backdated(t):
            pub.publish(s(str(t)))
        assert ctx.now_ns() == T0 + 120 * MS
    assert fired == [T0 + 50 * MS, T0 + 100 * MS]  # no timer fired on the way
    want = [T0 + 10 * MS, T0 + 60 * MS, T0 + 120 * MS]  # the future one: at "now"
    assert [c for topic, _, c in log.log if topic == "/late"] == want
    assert [c for topic, _, c in log.log if topic == "/late2"] == want
    ctx.close()
    rec = {}
    for m in BagReader(out).messages():
        rec.setdefault(m.topic, []).append(m.log_time_ns)
    assert rec["/late"] == want and rec["/late2"] == want
