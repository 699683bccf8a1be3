"""``McapWriter.splice``: a part of the graph recorded by another process is appended
chunk by chunk; every reader must see the same file as if it was written message by
message (mcap's indexed and stream readers, CRCs, message indexes, rosbags)."""

from __future__ import annotations

import io
import shutil
import struct
from pathlib import Path

import pytest

from lidar_registration.io.bags import McapWriter, read_mcap_stream, write_rosbag2_metadata

CLOUD, DIAG, ODOM = ("sensor_msgs/msg/PointCloud2", "diagnostic_msgs/msg/DiagnosticArray",
                     "nav_msgs/msg/Odometry")


def _payload(topic: str, i: int, size: int) -> bytes:
    return (f"{topic}:{i}:".encode() * (size // 8 + 1))[:size]


def _source(path: Path, n: int = 40, compression: str = "none") -> list[tuple]:
    """A part's recording (as a forked part writes it): big clouds, diagnostics."""
    msgs_ = []
    w = McapWriter(path, compression=compression, scratch=True, chunk_size=64 * 1024)
    for i in range(n):
        t = 1_000_000_000 + i * 100_000_000
        msgs_.append(("/points/deskewed", CLOUD, t, _payload("deskewed", i, 150_000)))
        if i % 4 == 0:
            msgs_.append(("/diagnostics", DIAG, t + 5, _payload("diag-child", i, 300)))
        msgs_.append(("/obstacles/markers", "visualization_msgs/msg/MarkerArray", t + 7,
                      _payload("markers", i, 2_000)))
    for topic, typ, t, data in msgs_:
        w.write_raw(topic, typ, data, t)
    w.close()
    return msgs_


def _own(w: McapWriter, first: bool) -> list[tuple]:
    """The recording part's own messages, before or after the splice."""
    out = []
    for i in range(0, 40, 2) if first else range(1, 40, 2):
        t = 1_000_000_000 + i * 100_000_000 + 3
        out.append(("/odometry/georeferenced", ODOM, t, _payload("odom", i, 700)))
        out.append(("/diagnostics", DIAG, t + 1, _payload("diag-parent", i, 200)))
        out.append(("/points/georeferenced", CLOUD, t + 2, _payload("geo", i, 90_000)))
    for topic, typ, t, data in out:
        w.write_raw(topic, typ, data, t)
    return out


def _write(path: Path, src: Path, splice: bool, background: bool = True,
           compression: str = "none") -> McapWriter:
    w = McapWriter(path, compression=compression, background=background,
                   tap_topics=frozenset({"/diagnostics"}), chunk_size=256 * 1024)
    _own(w, True)
    if splice:
        assert w.can_splice()
        assert w.splice(src) > 0
    else:
        for bm in read_mcap_stream(src):
            w.write_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
    _own(w, False)
    w.close()
    return w


def _indexed(path: Path) -> list[tuple]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        return sorted((ch.topic, sch.name, m.log_time, bytes(m.data))
                      for sch, ch, m in r.iter_messages(log_time_order=True))


def _stream(path: Path) -> list[tuple]:
    return sorted((bm.topic, bm.typename, bm.log_time_ns, bytes(bm.data))
                  for bm in read_mcap_stream(path))


def _check_message_indexes(path: Path) -> int:
    """Every chunk has message indexes, and each entry points at a message record of
    its channel with its log time (what Foxglove and ros2 bag seek with)."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, MessageIndex

    from lidar_registration.io.bags import _chunk_records

    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    checked = 0
    for ci in summary.chunk_indexes:
        assert ci.message_index_offsets, "a chunk without message indexes"
        off = ci.chunk_start_offset
        assert data[off] == 0x06  # a chunk record where the index says
        n = struct.unpack_from("<Q", data, off + 1)[0]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[off + 9:off + 9 + n])))
        assert (chunk.message_start_time, chunk.message_end_time) == \
            (ci.message_start_time, ci.message_end_time)
        recs = _chunk_records(chunk)
        for cid, mi_off in ci.message_index_offsets.items():
            assert data[mi_off] == 0x07
            n = struct.unpack_from("<Q", data, mi_off + 1)[0]
            mi = MessageIndex.read(ReadDataStream(io.BytesIO(data[mi_off + 9:mi_off + 9 + n])))
            assert mi.channel_id == cid
            for log_time, rel in mi.records:
                assert recs[rel] == 0x05
                ch, _seq, t = struct.unpack_from("<HIQ", recs, rel + 9)
                assert (ch, t) == (cid, log_time)
                checked += 1
    return checked


@pytest.mark.parametrize("background", [True, False])
def test_splice_gives_the_same_file_to_every_reader(tmp_path, background):
    src = tmp_path / ".part1.mcap"
    source = _source(src)
    spliced = _write(tmp_path / "spliced.mcap", src, splice=True, background=background)
    added = _write(tmp_path / "added.mcap", src, splice=False, background=background)
    a, b = _indexed(tmp_path / "spliced.mcap"), _indexed(tmp_path / "added.mcap")
    assert a == b
    assert len(a) == len(source) + 120
    assert _stream(tmp_path / "spliced.mcap") == a
    assert spliced.counts == added.counts
    assert (spliced.first_ns, spliced.last_ns) == (added.first_ns, added.last_ns)
    # the report's series kept while recording: the other part's diagnostics too
    key = lambda m: (m.log_time_ns, bytes(m.data))  # noqa: E731
    assert sorted(map(key, spliced.tapped)) == sorted(map(key, added.tapped))
    assert sum(m.topic == "/diagnostics" for m in spliced.tapped) == 10 + 40
    assert _check_message_indexes(tmp_path / "spliced.mcap") == len(a)
    # the summary's statistics count every message, per channel
    from mcap.reader import make_reader

    with open(tmp_path / "spliced.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    per_topic = {summary.channels[c].topic: n
                 for c, n in summary.statistics.channel_message_counts.items()}
    assert per_topic == spliced.counts
    assert summary.statistics.message_count == len(a)
    assert summary.statistics.message_start_time == min(m[2] for m in a)
    assert summary.statistics.message_end_time == max(m[2] for m in a)


def test_spliced_recording_opens_with_rosbags_as_a_rosbag2_bag(tmp_path):
    from rosbags.rosbag2 import Reader

    src = tmp_path / ".part1.mcap"
    _source(src, n=12)
    bag = tmp_path / "bag"
    bag.mkdir()
    _write(bag / "output.mcap", src, splice=True)
    write_rosbag2_metadata(bag)
    expected = _indexed(bag / "output.mcap")
    with Reader(bag) as r:
        got = sorted((c.topic, c.msgtype, t, bytes(d)) for c, t, d in r.messages())
    assert got == expected


def test_splice_into_a_compressed_recording(tmp_path):
    src = tmp_path / ".part1.mcap"
    _source(src, n=10)
    _write(tmp_path / "z.mcap", src, splice=True, compression="zstd")
    _write(tmp_path / "plain.mcap", src, splice=False)
    assert _indexed(tmp_path / "z.mcap") == _indexed(tmp_path / "plain.mcap")
    assert (tmp_path / "z.mcap").stat().st_size < (tmp_path / "plain.mcap").stat().st_size
    assert _check_message_indexes(tmp_path / "z.mcap") > 0


def test_splice_of_a_compressed_source(tmp_path):
    src = tmp_path / ".part1.mcap"
    _source(src, n=10, compression="zstd")
    _write(tmp_path / "s.mcap", src, splice=True)
    _write(tmp_path / "a.mcap", src, splice=False)
    assert _indexed(tmp_path / "s.mcap") == _indexed(tmp_path / "a.mcap")


def test_splice_of_a_source_cut_short_keeps_its_complete_chunks(tmp_path):
    src = tmp_path / ".part1.mcap"
    _source(src, n=30)
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    _write(tmp_path / "s.mcap", cut, splice=True)
    _write(tmp_path / "a.mcap", cut, splice=False)
    got = _indexed(tmp_path / "s.mcap")
    assert got == _indexed(tmp_path / "a.mcap")
    assert 60 + 20 < len(got) < 60 + 60 + 75  # some of the source, not all of it


def test_merge_falls_back_to_messages_when_the_writer_cannot_splice(tmp_path, monkeypatch):
    from lidar_registration.offline import _merge_recording
    from lidar_registration.runtime.replay import ReplayContext

    src = tmp_path / ".part1.mcap"
    _source(src, n=8)
    keep = tmp_path / "keep.mcap"
    shutil.copy(src, keep)
    expected = _stream(keep)
    for can in (True, False):
        monkeypatch.setattr(McapWriter, "can_splice", lambda self, c=can: c)
        shutil.copy(keep, src)
        out = tmp_path / f"out_{can}.mcap"
        ctx = ReplayContext(record_path=out)
        _merge_recording(src, ctx)
        ctx.close()
        assert not src.exists()
        assert _indexed(out) == expected


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_messages_larger_than_a_chunk_written_directly_read_the_same(tmp_path, monkeypatch,
                                                                     compression):
    # a cloud bigger than the chunk size is a chunk of its own written from its bytes:
    # the same file to every reader as through the mcap Writer's chunk builder
    src = tmp_path / ".part1.mcap"
    _source(src, n=16)
    files = {}
    for direct in (True, False):
        if not direct:
            monkeypatch.setattr(McapWriter, "can_splice", lambda self: False)
        path = tmp_path / f"direct_{direct}.mcap"
        w = McapWriter(path, compression=compression, background=direct,
                       chunk_size=64 * 1024)
        assert w._direct is direct
        _own(w, True)
        for bm in read_mcap_stream(src):
            w.write_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
        _own(w, False)
        w.close()
        files[direct] = path
    got = _indexed(files[True])
    assert got == _indexed(files[False])
    assert _stream(files[True]) == got
    assert _check_message_indexes(files[True]) == len(got)
    from mcap.reader import make_reader

    with open(files[True], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(got)
    big = [ci for ci in summary.chunk_indexes if ci.uncompressed_size > 64 * 1024]
    assert len(big) >= 16 + 40  # every cloud in a chunk of its own
