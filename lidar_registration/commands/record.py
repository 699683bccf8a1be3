"""``lidar-registration record -o OUT.mcap TOPIC... | --all``: record DDS topics into MCAP.

Like ``ros2 bag record``: a topic's type and QoS come from DDS discovery of its publishers
(the subscription is reliable if every publisher is, transient-local if every publisher is,
so latched maps and ``/tf_static`` are recorded by a late recorder too); samples are written
as the raw CDR bytes received (no re-serialisation) with the receive time as log time
(``--use-sim-time``: the ``/clock`` time). Stops on Ctrl-C / SIGTERM, after ``--duration``
seconds, or when ``--max-messages TOPIC=N`` counts are reached; the MCAP is always closed.
"""

from __future__ import annotations

import argparse
import logging
import time

log = logging.getLogger("lidar_registration.commands.record")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("topics", nargs="*", help="topics to record")
    parser.add_argument("-o", "--output", required=True, help="output .mcap file")
    parser.add_argument("-a", "--all", action="store_true", help="every discovered topic")
    parser.add_argument("--type", action="append", default=[], metavar="TOPIC=TYPE",
                        help="subscribe TOPIC as TYPE right away (no discovery wait)")
    parser.add_argument("--qos", choices=("auto", "reliable", "best_effort"), default="auto")
    parser.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    parser.add_argument("--max-messages", action="append", default=[], metavar="TOPIC=N",
                        help="stop once every listed topic has N messages")
    parser.add_argument("--compression", choices=("none", "lz4", "zstd"), default="none",
                        help="MCAP chunk compression (none, as ros2 bag record: keeps up "
                             "with several 130k-point clouds at 10 Hz)")
    parser.add_argument("--use-sim-time", action="store_true",
                        help="log times from /clock instead of the system clock")


class Recorder:
    """Subscribes to topics as their publishers appear and writes samples to MCAP."""

    def __init__(self, ctx, writer, topics: list[str], all_topics: bool, qos_mode: str,
                 types: dict[str, str]) -> None:
        self.ctx = ctx
        self.writer = writer
        self.wanted = {"/" + t.lstrip("/") for t in topics}
        self.all = all_topics
        self.qos_mode = qos_mode
        self.subs: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.latency_ms: dict[str, list[float]] = {}
        for topic, typename in types.items():
            self._subscribe("/" + topic.lstrip("/"), typename, [])

    def _subscribe(self, topic: str, typename: str, pubs: list[dict]) -> None:
        from lidar_registration.runtime import QoS

        if self.qos_mode == "reliable":
            qos = QoS.default(depth=1000)
        elif self.qos_mode == "best_effort":
            qos = QoS(reliable=False, depth=1000)
        else:
            reliable = all(p["qos"].reliable for p in pubs) if pubs else True
            transient = bool(pubs) and all(p["qos"].transient_local for p in pubs)
            qos = QoS(reliable=reliable, transient_local=transient, depth=1000)
        self.counts[topic] = 0
        self.latency_ms[topic] = []

        def on_sample(data: bytes, source_ns: int, topic: str = topic,
                      typename: str = typename) -> None:
            now = time.time_ns()
            log_ns = self.ctx.now_ns() if self.ctx.use_sim_time else now
            self.writer.write_raw(topic, typename, data, log_ns, publish_time_ns=source_ns)
            self.counts[topic] += 1
            self.latency_ms[topic].append((now - source_ns) * 1e-6)

        self.subs[topic] = self.ctx.create_raw_subscription(None, typename, topic, on_sample,
                                                            qos)
        log.info("recording %s [%s] (%s, %s)", topic, typename, qos.reliability,
                 qos.durability)

    def poll_discovery(self) -> None:
        by_topic: dict[str, list[dict]] = {}
        for p in self.ctx.discovered_publications():
            if p["typename"] is None or p["topic"] in self.subs:
                continue
            if p["topic"] in ("/clock", "/rosout", "/parameter_events"):
                if p["topic"] not in self.wanted:
                    continue
            if self.all or p["topic"] in self.wanted:
                by_topic.setdefault(p["topic"], []).append(p)
        for topic, pubs in by_topic.items():
            types = {p["typename"] for p in pubs}
            if len(types) > 1:
                log.error("topic %s has publishers of several types %s: not recorded", topic,
                          sorted(types))
                continue
            self._subscribe(topic, types.pop(), pubs)


def record(args: argparse.Namespace, stop=None) -> dict:
    """Record until ``stop()``, the duration, or the message counts; returns counts."""
    from lidar_registration.io.bags import McapWriter
    from lidar_registration.runtime.dds import DdsContext

    if not args.topics and not args.all and not args.type:
        raise ValueError("name topics to record, or --all")
    types = {}
    for spec in args.type:
        topic, sep, typename = spec.partition("=")
        if not sep:
            raise ValueError(f"--type '{spec}' is not TOPIC=TYPE")
        types[topic] = typename
    limits = {}
    for spec in args.max_messages:
        topic, sep, n = spec.partition("=")
        if not sep:
            raise ValueError(f"--max-messages '{spec}' is not TOPIC=N")
        limits["/" + topic.lstrip("/")] = int(n)
    stop = stop or (lambda: False)
    ctx = DdsContext(use_sim_time=args.use_sim_time)
    writer = McapWriter(args.output, compression=getattr(args, "compression", "none"))
    rec = Recorder(ctx, writer, args.topics, args.all, args.qos, types)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    next_discovery = 0.0
    try:
        while not stop() and not ctx.is_shutdown:
            if time.monotonic() >= next_discovery:
                rec.poll_discovery()
                next_discovery = time.monotonic() + 0.25
            ctx.spin_once(0.05)
            if t_end is not None and time.monotonic() >= t_end:
                break
            if limits and all(rec.counts.get(t, 0) >= n for t, n in limits.items()):
                break
    finally:
        writer.close()
        ctx.shutdown()
    import numpy as np

    lat = {t: {"p50_ms": float(np.percentile(v, 50)), "p95_ms": float(np.percentile(v, 95))}
           for t, v in rec.latency_ms.items() if v}
    return {"counts": dict(rec.counts), "latency": lat, "output": str(args.output)}


def run(args: argparse.Namespace) -> int:
    from lidar_registration.commands import stop_flag_on_signals

    stopped = stop_flag_on_signals()
    try:
        result = record(args, stop=stopped)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    print(f"wrote {result['output']}")
    for topic, n in sorted(result["counts"].items()):
        lat = result["latency"].get(topic)
        extra = f" (latency p50 {lat['p50_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms)" if lat else ""
        print(f"  {topic}: {n}{extra}")
    return 0
