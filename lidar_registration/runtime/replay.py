"""In-process replay backend: a bag drives the nodes on bag time, deterministically.

- Bag messages are delivered in log-time order; the clock (``use_sim_time``
  semantics) is the log time of the message being delivered.
- Timers fire on bag time: before a message at time t is delivered, every timer
  due at or before t fires, in due-time order (ties: creation order).
- Publications are routed through the same topic graph as live backends: a
  message published inside a callback (subscription or timer) is queued and
  delivered, in FIFO order, after that callback returns and before the next bag
  message, at the same time.
- QoS matching follows ROS 2 (a reliable subscription does not receive from a
  best-effort publisher; a warning is logged); transient-local publishers keep
  their last ``depth`` messages for late subscriptions, which get them at the next
  executor step (never inside the subscribing node's constructor).
- Optionally every topic (inputs and outputs) is recorded to an MCAP.

No threads, no wall clock: the same bag and parameters give the same outputs.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lidar_registration import msgs
from lidar_registration.runtime.context import (
    Context,
    PublisherHandle,
    SubscriptionHandle,
    TimerHandle,
)
from lidar_registration.runtime.qos import QoS, qos_compatible

__all__ = ["ReplayContext", "ReplayStats"]

log = logging.getLogger(__name__)

#: QoS a bag "publisher" offers (like ros2 bag play: reliable; latched topics transient-local)
_BAG_QOS = QoS.default(100)
_BAG_LATCHED_QOS = QoS.transient_local(100)


@dataclass
class _Sub:
    node: Any
    typename: str
    topic: str
    callback: Callable[[Any], None]
    qos: QoS
    active: bool = True


class _ReplaySubscription(SubscriptionHandle):
    def __init__(self, ctx: ReplayContext, sub: _Sub) -> None:
        self._ctx = ctx
        self._sub = sub

    def destroy(self) -> None:
        self._sub.active = False
        subs = self._ctx._subs.get(self._sub.topic, [])
        if self._sub in subs:
            subs.remove(self._sub)


class _ReplayPublisher(PublisherHandle):
    def __init__(self, ctx: ReplayContext, node: Any, typename: str, topic: str,
                 qos: QoS) -> None:
        self._ctx = ctx
        self.node = node
        self.typename = typename
        self.topic = topic
        self.qos = qos
        self.latched: deque = deque(maxlen=max(qos.depth, 1))

    def publish(self, msg: Any) -> None:
        if getattr(msg, "__msgtype__", self.typename) != self.typename:
            raise TypeError(f"publisher on {self.topic} is {self.typename}, "
                            f"got {msg.__msgtype__}")
        if self.qos.transient_local:
            self.latched.append(msg)
        self._ctx._route(self.topic, self.typename, msg, self.qos, source=self)


@dataclass(order=True)
class _Timer:
    due_ns: int
    seq: int
    period_ns: int = field(compare=False)
    callback: Callable[[], None] = field(compare=False)
    cancelled: bool = field(default=False, compare=False)


class _ReplayTimer(TimerHandle):
    def __init__(self, timer: _Timer) -> None:
        self._timer = timer

    def cancel(self) -> None:
        self._timer.cancelled = True


@dataclass
class ReplayStats:
    bag_messages: int = 0
    delivered: int = 0
    published: int = 0
    timers_fired: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    by_topic: dict[str, int] = field(default_factory=dict)


class ReplayContext(Context):
    """Deterministic in-process executor driven by bag time.

    ``record_path``: write every topic (bag inputs and node outputs) to this MCAP
    (``record_compression``: lz4 by default, ~4x faster to write than zstd for ~30 %
    more bytes on point clouds; "zstd" or "none");
    ``record_topics``: restrict recording to these topics; ``record_tap``: topics whose
    recorded messages are also kept (``recorded_tap`` after :meth:`close`);
    ``record_scratch``: the recording is a temporary one (see ``McapWriter.scratch``).
    """

    name = "replay"

    def __init__(self, record_path: str | Path | None = None,
                 record_topics: Iterable[str] | None = None, start_ns: int = 0,
                 record_every: dict[str, int] | None = None,
                 record_compression: str = "lz4",
                 record_tap: Iterable[str] = (), record_scratch: bool = False) -> None:
        super().__init__()
        self.use_sim_time = True
        self._now_ns = int(start_ns)
        self._subs: dict[str, list[_Sub]] = {}
        self._pubs: dict[str, list[_ReplayPublisher]] = {}
        self._timers: list[_Timer] = []
        self._timer_seq = 0
        self._queue: deque = deque()
        self._delivering = False
        self._warned: set[tuple[str, str]] = set()
        self.stats = ReplayStats()
        self._recorder = None
        self._record_topics = set(record_topics) if record_topics is not None else None
        #: topic -> n: record only every n-th message of that topic (bulky derived clouds)
        self._record_every = {t: max(int(n), 1) for t, n in (record_every or {}).items()}
        self._record_seen: dict[str, int] = {}
        self.record_skipped: dict[str, int] = {}
        #: after close(): the recorded messages of ``record_tap``'s topics, in record order
        self.recorded_tap: list = []
        if record_path is not None:
            from lidar_registration.io.bags import McapWriter

            # compressed and written by the writer's thread, beside the nodes' work
            self._recorder = McapWriter(record_path, compression=record_compression,
                                        background=True, tap_topics=frozenset(record_tap),
                                        scratch=record_scratch)

    # -- Context interface -------------------------------------------------------
    def now_ns(self) -> int:
        return self._now_ns

    @contextlib.contextmanager
    def backdated(self, stamp_ns: int) -> Iterator[None]:
        """See :meth:`Context.backdated`: publications from a node's finalize (offline
        smoothing publishes its clouds and odometry after the bag's end) are then recorded
        at their own time, where a viewer's timeline expects them. Only into the past (a
        later stamp leaves the clock); what is queued is delivered inside the block."""
        saved = self._now_ns
        self._now_ns = min(int(stamp_ns), saved)
        try:
            yield
            self._drain()
        finally:
            self._now_ns = saved

    def create_publisher(self, node: Any, typename: str, topic: str,
                         qos: QoS) -> PublisherHandle:
        msgs.get_type(typename)
        pub = _ReplayPublisher(self, node, typename, topic, qos)
        self._pubs.setdefault(topic, []).append(pub)
        return pub

    def create_subscription(self, node: Any, typename: str, topic: str,
                            callback: Callable[[Any], None], qos: QoS) -> SubscriptionHandle:
        msgs.get_type(typename)
        sub = _Sub(node, typename, topic, callback, qos)
        self._subs.setdefault(topic, []).append(sub)
        if qos.transient_local:
            # queued, not delivered here: the subscribing node may still be in its
            # constructor. They arrive at the next executor step (message, timer,
            # publication or spin_until), before anything else.
            for pub in self._pubs.get(topic, []):
                if pub.qos.transient_local and self._match(pub.qos, sub, topic):
                    for msg in pub.latched:
                        self._queue.append((sub, msg))
        return _ReplaySubscription(self, sub)

    def create_timer(self, node: Any, period_ns: int,
                     callback: Callable[[], None]) -> TimerHandle:
        self._timer_seq += 1
        timer = _Timer(self._now_ns + period_ns, self._timer_seq, period_ns, callback)
        heapq.heappush(self._timers, timer)
        return _ReplayTimer(timer)

    # -- routing -----------------------------------------------------------------
    def _match(self, offered: QoS, sub: _Sub, topic: str) -> bool:
        ok, reason = qos_compatible(offered, sub.qos)
        if not ok:
            key = (topic, sub.node.get_name() if sub.node else "")
            if key not in self._warned:
                self._warned.add(key)
                log.warning("New publisher discovered on topic '%s', offering incompatible QoS."
                            " No messages will be received from it by '%s'. Last incompatible "
                            "policy: %s", topic, key[1], reason)
        return ok

    def _route(self, topic: str, typename: str, msg: Any, qos: QoS, source: Any) -> None:
        self.stats.published += 1
        self._record(topic, typename, msg=msg)
        for sub in list(self._subs.get(topic, [])):
            if sub.typename != typename:
                key = (topic, "type")
                if key not in self._warned:
                    self._warned.add(key)
                    log.warning("topic '%s': subscription type %s != published type %s",
                                topic, sub.typename, typename)
                continue
            if self._match(qos, sub, topic):
                self._queue.append((sub, msg))
        if not self._delivering:
            self._drain()

    def _drain(self) -> None:
        if self._delivering:
            return
        self._delivering = True
        try:
            while self._queue:
                sub, msg = self._queue.popleft()
                if sub.active:
                    self.stats.delivered += 1
                    sub.callback(msg)
        finally:
            self._delivering = False

    def _record(self, topic: str, typename: str, msg: Any = None, data: bytes | None = None
                ) -> None:
        if self._recorder is None:
            return
        if self._record_topics is not None and topic not in self._record_topics:
            return
        every = self._record_every.get(topic)
        if every is not None:
            seen = self._record_seen.get(topic, 0)
            self._record_seen[topic] = seen + 1
            if seen % every:
                self.record_skipped[topic] = self.record_skipped.get(topic, 0) + 1
                return
        try:
            if data is not None:
                self._recorder.write_raw(topic, typename, data, self._now_ns)
            else:
                self._recorder.write(topic, msg, self._now_ns, typename)
        except Exception as exc:  # a message the recorder cannot serialise is skipped, loudly
            log.error("recording %s failed: %s", topic, exc)

    def _fire_timers_until(self, t_ns: int) -> None:
        while self._timers and self._timers[0].due_ns <= t_ns:
            timer = heapq.heappop(self._timers)
            if timer.cancelled:
                continue
            self._now_ns = timer.due_ns
            self.stats.timers_fired += 1
            self._drain()  # anything still queued comes first
            self._delivering = True  # publications inside the timer queue up (FIFO)
            try:
                timer.callback()
            finally:
                self._delivering = False
            self._drain()
            timer.due_ns += timer.period_ns
            heapq.heappush(self._timers, timer)

    # -- driving -----------------------------------------------------------------
    def inject(self, topic: str, typename: str, msg: Any, t_ns: int,
               raw: bytes | None = None) -> None:
        """Deliver one external (bag) message at time ``t_ns``."""
        if t_ns < self._now_ns:
            # a bag whose log time goes backwards: keep the clock monotonic, deliver now
            log.warning("log time went backwards on %s (%d < %d ns): delivered at %d",
                        topic, t_ns, self._now_ns, self._now_ns)
            t_ns = self._now_ns
        self._drain()  # latched messages queued for new subscriptions
        if self.stats.start_ns is None:
            self.stats.start_ns = t_ns
            if self._now_ns == 0:
                self._now_ns = t_ns
                for timer in self._timers:
                    timer.due_ns = t_ns + timer.period_ns
                heapq.heapify(self._timers)
        self._fire_timers_until(t_ns)
        self._now_ns = t_ns
        self.stats.end_ns = t_ns
        self.stats.bag_messages += 1
        self.stats.by_topic[topic] = self.stats.by_topic.get(topic, 0) + 1
        if raw is not None:
            self._record(topic, typename, data=raw)
        elif msg is not None:
            self._record(topic, typename, msg=msg)
        offered = _BAG_LATCHED_QOS if topic == "/tf_static" else _BAG_QOS
        subs = [s for s in self._subs.get(topic, []) if s.typename == typename]
        if msg is None and subs:
            msg = msgs.deserialize(raw, typename)
        for sub in subs:
            if self._match(offered, sub, topic):
                self._queue.append((sub, msg))
        self._drain()

    def graph(self) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
        """``(topic -> names of the nodes publishing it, topic -> names subscribing)``."""
        pubs = {t: {p.node.get_name() for p in ps if p.node is not None}
                for t, ps in self._pubs.items()}
        subs = {t: {s.node.get_name() for s in ss if s.node is not None}
                for t, ss in self._subs.items()}
        return pubs, subs

    def record_raw(self, topic: str, typename: str, data: bytes | memoryview,
                   log_time_ns: int) -> None:
        """Write one serialised message to the recording as it is (no decimation): how a
        recording made elsewhere (another process's part of the graph) is merged in."""
        if self._recorder is not None:
            self._recorder.write_raw(topic, typename, data, log_time_ns)

    def splice_recording(self, path: str | Path) -> bool:
        """Append a recording made elsewhere (another process's part of the graph, an
        uncompressed MCAP of :class:`~lidar_registration.io.bags.McapWriter`) chunk by
        chunk (``McapWriter.splice``); False if this recorder cannot (nothing written:
        use :meth:`record_raw` per message then)."""
        if self._recorder is None or not self._recorder.can_splice():
            return False
        self._recorder.splice(path)
        return True

    def wants(self, topic: str) -> bool:
        return bool(self._subs.get(topic))

    def play(self, messages: Iterable[Any], remap: dict[str, str] | None = None,
             progress: Callable[[Any], None] | None = None) -> ReplayStats:
        """Feed :class:`~lidar_registration.io.bags.BagMessage` items (log-time order)."""
        remap = remap or {}
        for bm in messages:
            topic = remap.get(bm.topic, bm.topic)
            try:
                msg = msgs.deserialize(bm.data, bm.typename) if self.wants(topic) else None
            except Exception as exc:
                log.error("cannot deserialise %s on %s: %s", bm.typename, bm.topic, exc)
                self.stats.by_topic[f"{topic} (undecodable)"] = \
                    self.stats.by_topic.get(f"{topic} (undecodable)", 0) + 1
                continue
            self.inject(topic, bm.typename, msg, bm.log_time_ns, raw=bm.data)
            if progress is not None:
                progress(bm)
        return self.stats

    def spin_until(self, t_ns: int) -> None:
        """Advance the clock to ``t_ns``, firing due timers (no messages)."""
        self._drain()
        self._fire_timers_until(t_ns)
        self._now_ns = max(self._now_ns, t_ns)

    def spin(self) -> None:
        raise RuntimeError("the replay backend is driven by play()/inject(), not spin()")

    def close(self) -> None:
        if self._recorder is not None:
            self._recorder.close()
            self.recorded_tap = self._recorder.tapped
            self._recorder = None

    def shutdown(self) -> None:
        self.close()
