"""``lidar-registration play BAG [--rate R] [--clock] [--loop]``: publish a bag over DDS.

Like ``ros2 bag play``: every topic of the bag (or ``--topics``) is published with the
message timing of the bag scaled by ``--rate``, as the raw CDR bytes stored in the bag (no
re-serialisation). QoS per topic: the recorded ``offered_qos_profiles`` where the bag has
them (transient-local for latched topics such as ``/tf_static``), else reliable keep-last
``--depth``. ``--clock`` publishes ``/clock`` (reliable, keep-last 1, which ROS 2's best-effort
``/clock`` subscriptions match) at the bag time of each message and at ``--clock-rate`` Hz in
between. ``--delay`` / ``--wait-for TOPIC[=N]`` give discovery time before the first message.
"""

from __future__ import annotations

import argparse
import logging
import time

log = logging.getLogger("lidar_registration.commands.play")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="MCAP file, rosbag2 folder or ROS 1 .bag")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    parser.add_argument("--clock", action="store_true", help="publish /clock (bag time)")
    parser.add_argument("--clock-rate", type=float, default=40.0,
                        help="/clock publications per second between messages")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    parser.add_argument("--topics", nargs="+", default=None, help="only these topics")
    parser.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                        help="publish topic FROM as TO (repeatable)")
    parser.add_argument("--depth", type=int, default=100,
                        help="history depth of the publishers (reliable keep-last)")
    parser.add_argument("--delay", type=float, default=1.0,
                        help="seconds to wait after creating the publishers (discovery)")
    parser.add_argument("--wait-for", action="append", default=[], metavar="TOPIC[=N]",
                        help="before playing, wait until TOPIC has N (1) matched subscribers")
    parser.add_argument("--wait-timeout", type=float, default=30.0)
    parser.add_argument("--start-offset", type=float, default=0.0,
                        help="skip this many seconds of the bag")
    parser.add_argument("--duration", type=float, default=None,
                        help="play at most this many seconds of bag time")
    parser.add_argument("--linger", type=float, default=1.0,
                        help="seconds to keep the publishers alive after the last message")


def topic_qos(qos_text: str, topic: str, depth: int):
    """The QoS to offer for a bag topic, from its recorded ``offered_qos_profiles`` text."""
    from lidar_registration.io.bags import LATCHED_TOPICS
    from lidar_registration.runtime import QoS

    text = (qos_text or "").lower()
    latched = topic in LATCHED_TOPICS or topic.lstrip("/") in LATCHED_TOPICS
    if "transient_local" in text or latched:
        return QoS.transient_local(depth=max(1, min(depth, 100)))
    if "best_effort" in text:
        return QoS(reliable=False, depth=depth)
    return QoS.default(depth=depth)


def _remap_table(remaps: list[str]) -> dict[str, str]:
    table = {}
    for r in remaps:
        src, sep, dst = r.partition(":=")
        if not sep:
            raise ValueError(f"remapping '{r}' is not FROM:=TO")
        table["/" + src.lstrip("/")] = "/" + dst.lstrip("/")
    return table


def play(args: argparse.Namespace, ctx=None, stop=None) -> dict:
    """Play the bag; returns ``{topic: messages_published, ...}`` and timing stats."""
    from lidar_registration import msgs
    from lidar_registration.io.bags import BagReader
    from lidar_registration.runtime.dds import DdsContext

    reader = BagReader(args.bag)
    infos = reader.topics()
    topics = [t for t in infos if args.topics is None or t in args.topics]
    if args.topics:
        missing = sorted(set(args.topics) - set(infos))
        if missing:
            log.warning("topics not in the bag: %s", ", ".join(missing))
    remap = _remap_table(args.remap)
    own_ctx = ctx is None
    ctx = ctx or DdsContext()
    writers = {}
    for t in topics:
        out = remap.get("/" + t.lstrip("/"), "/" + t.lstrip("/"))
        writers[t] = ctx.create_publisher(None, infos[t].typename, out,
                                          topic_qos(infos[t].qos, t, args.depth))
    clock_w = None
    if args.clock:
        from lidar_registration.runtime import QoS

        clock_w = ctx.create_publisher(None, "rosgraph_msgs/msg/Clock", "/clock",
                                       QoS(reliable=True, depth=1))
    stop = stop or (lambda: False)

    def publish_clock(t_ns: int) -> None:
        if clock_w is not None:
            clock_w.publish(msgs.get_type("rosgraph_msgs/msg/Clock")(clock=msgs.ns_to_stamp(t_ns)))

    time.sleep(max(0.0, args.delay))
    for spec in args.wait_for:
        name, _, n = spec.partition("=")
        name = "/" + name.lstrip("/")
        want = int(n or 1)
        w = next((w for w in writers.values() if w.topic == name), None)
        if w is None:
            log.warning("--wait-for %s: not a published topic", name)
            continue
        deadline = time.monotonic() + args.wait_timeout
        while w.matched_count() < want and time.monotonic() < deadline and not stop():
            time.sleep(0.05)
        if w.matched_count() < want:
            log.warning("--wait-for %s: %d of %d subscribers after %.0f s", name,
                        w.matched_count(), want, args.wait_timeout)
    counts: dict[str, int] = {t: 0 for t in topics}
    span = reader.time_span_ns()
    rate = args.rate if args.rate > 0 else 1.0
    late_ms: list[float] = []
    loops = 0
    while span is not None and not stop():
        start_ns = span[0] + int(args.start_offset * 1e9)
        end_ns = span[1] if args.duration is None else start_ns + int(args.duration * 1e9)
        wall0 = time.monotonic()
        clock_period = 1.0 / args.clock_rate if args.clock_rate > 0 else None
        publish_clock(start_ns)
        for m in reader.messages(topics=topics, start_ns=start_ns, end_ns=end_ns):
            if stop():
                break
            due = wall0 + (m.log_time_ns - start_ns) * 1e-9 / rate
            while True:
                left = due - time.monotonic()
                if left <= 0 or stop():
                    break
                step = min(left, clock_period) if clock_period else left
                time.sleep(step)
                if clock_w is not None and time.monotonic() < due:
                    elapsed = (time.monotonic() - wall0) * rate
                    publish_clock(start_ns + int(elapsed * 1e9))
            late_ms.append(max(0.0, (time.monotonic() - due) * 1e3))
            publish_clock(m.log_time_ns)
            writers[m.topic].write(m.data)
            counts[m.topic] += 1
        loops += 1
        if not args.loop:
            break
    time.sleep(max(0.0, args.linger))
    if own_ctx:
        ctx.shutdown()
    import numpy as np

    late = np.asarray(late_ms) if late_ms else np.zeros(1)
    return {"published": counts, "loops": loops,
            "late_ms_p50": float(np.percentile(late, 50)),
            "late_ms_p95": float(np.percentile(late, 95))}


def run(args: argparse.Namespace) -> int:
    from lidar_registration.commands import stop_flag_on_signals

    stopped = stop_flag_on_signals()
    try:
        result = play(args, stop=stopped)
    except (FileNotFoundError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    total = sum(result["published"].values())
    print(f"published {total} messages on {len(result['published'])} topics "
          f"(lateness p50 {result['late_ms_p50']:.1f} ms, p95 {result['late_ms_p95']:.1f} ms)")
    for topic, n in sorted(result["published"].items()):
        print(f"  {topic}: {n}")
    return 0
