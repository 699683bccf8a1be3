"""Sensor faults written into bag copies (MCAP via McapWriter) for the reliability tests.

Every function reads a bag, writes a faulty copy and returns how many messages of each
topic the copy holds (the accounting tests compare node input counts with it).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

from lidar_registration.io.bags import BagMessage, BagReader, McapWriter


def _write(out: Path, messages: Iterable[BagMessage]) -> dict[str, int]:
    with McapWriter(out) as w:
        for bm in messages:
            w.write_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
        return dict(w.counts)


def _start(bag: Path) -> int:
    span = BagReader(bag).time_span_ns()
    return span[0]


def drop(bag: Path, out: Path, topic: str, start_s: float, duration_s: float
         ) -> dict[str, int]:
    """Remove ``topic`` messages logged in [start, start + duration) s after the bag start
    (IMU gap, LiDAR stop/restart, silent GNSS outage)."""
    t0 = _start(bag)
    lo, hi = t0 + int(start_s * 1e9), t0 + int((start_s + duration_s) * 1e9)
    return _write(out, (bm for bm in BagReader(bag).messages()
                        if not (bm.topic == topic and lo <= bm.log_time_ns < hi)))


def loop(bag: Path, out: Path, times: int = 2) -> dict[str, int]:
    """The bag played ``times`` times back to back with its own stamps: at each restart the
    message stamps jump back by the bag length (``ros2 bag play --loop`` with sim time). The
    log times keep increasing (as a recorder of the looped playback would write them)."""
    reader = BagReader(bag)
    t0, t1 = reader.time_span_ns()
    period = t1 - t0 + 100_000_000

    def gen() -> Iterable[BagMessage]:
        for k in range(times):
            for bm in BagReader(bag).messages():
                if k and bm.topic == "/tf_static":
                    continue
                yield BagMessage(bm.topic, bm.typename, bm.log_time_ns + k * period, bm.data)
    return _write(out, gen())


def reorder(bag: Path, out: Path, topics: tuple[str, ...], every: int = 7,
            duplicate_every: int = 0) -> dict[str, int]:
    """Swap every ``every``-th message of each topic with the next one of that topic (the
    stamps then arrive out of order), and write every ``duplicate_every``-th one twice
    (duplicate stamps)."""
    pending: dict[str, BagMessage] = {}
    seen: dict[str, int] = {}

    def gen() -> Iterable[BagMessage]:
        for bm in BagReader(bag).messages():
            if bm.topic not in topics:
                yield bm
                continue
            seen[bm.topic] = seen.get(bm.topic, 0) + 1
            n = seen[bm.topic]
            held = pending.pop(bm.topic, None)
            if held is None and n % every == 0:
                pending[bm.topic] = bm  # hold: written after the next one
                continue
            yield bm
            if held is not None:
                yield BagMessage(held.topic, held.typename, bm.log_time_ns, held.data)
            if duplicate_every and n % duplicate_every == 0:
                yield bm
        yield from pending.values()
    return _write(out, gen())


def transform(bag: Path, out: Path, fn: Callable[[BagMessage], BagMessage | None]
              ) -> dict[str, int]:
    """Any per-message change (``fn`` returns the message to write or None to drop it)."""
    return _write(out, (m for m in (fn(bm) for bm in BagReader(bag).messages())
                        if m is not None))
