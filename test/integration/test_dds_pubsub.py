"""Cyclone DDS backend on loopback: 130,000-point clouds between processes, the ROS 2 wire
conventions as another participant sees them, QoS matching like ROS 2 (incompatible
reliability refused with a warning; transient-local delivered to late joiners)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from dds_support import (  # noqa: E402
    CLOUD_TYPE,
    HERE,
    N_POINTS,
    crc,
    fresh_domain,
    json_lines,
    make_cloud,
    node_cmd,
    spawn,
)

from lidar_registration.msgs import pointcloud2 as pc2  # noqa: E402
from lidar_registration.runtime import QoS  # noqa: E402
from lidar_registration.runtime.dds import DdsContext  # noqa: E402

PUBLISHER = [sys.executable, str(HERE / "dds_support.py"), "publish"]


def _finish(proc: subprocess.Popen, timeout: float = 20.0) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


class _Collect:
    def __init__(self) -> None:
        self.msgs: list = []

    def __call__(self, msg) -> None:
        self.msgs.append(msg)


def test_large_clouds_between_processes_and_wire_conventions():
    """10 clouds of 130,000 points, reliable, another process -> here: all arrive intact
    (content equal to an independently rebuilt cloud), and DDS discovery shows the ROS 2
    names, type hash, enclave and node name."""
    from cyclonedds.builtin import (
        BuiltinDataReader,
        BuiltinTopicDcpsParticipant,
        BuiltinTopicDcpsPublication,
    )
    from cyclonedds.qos import Policy
    from rosbags.typesys import Stores, get_typestore

    domain = fresh_domain()
    ctx = DdsContext(domain_id=domain)
    try:
        got = _Collect()
        ctx.create_subscription(None, CLOUD_TYPE, "/dds_test/points", got, QoS.default())
        pubs = BuiltinDataReader(ctx._participant, BuiltinTopicDcpsPublication)
        parts = BuiltinDataReader(ctx._participant, BuiltinTopicDcpsParticipant)
        proc = spawn(PUBLISHER + ["--count", "10"], domain)
        ok = ctx.spin_until(lambda: len(got.msgs) >= 10, 60)
        nodes_seen = ctx.discovered_nodes()  # while the publisher holds on (--hold 1 s)
        out = _finish(proc)
        assert ok, f"received {len(got.msgs)} of 10 clouds; publisher said:\n{out}"
        sent = [e for e in json_lines(out) if e["event"] == "tx"]
        assert [e["crc32"] for e in sent] == [crc(m) for m in got.msgs]
        for seq, m in enumerate(got.msgs):
            assert m.width == N_POINTS and m.point_step == 22
            want = pc2.read_points(make_cloud(seq))
            have = pc2.read_points(m)
            for f in want.dtype.names:
                np.testing.assert_array_equal(have[f], want[f])

        # what another DDS participant sees of the publisher
        hash_pc2 = get_typestore(Stores.ROS2_JAZZY).hash_rihs01(CLOUD_TYPE)
        assert hash_pc2 == ("RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa1"
                            "24bae2b5")
        ep = [s for s in pubs.read(256) if s.topic_name == "rt/dds_test/points"]
        assert ep, "publisher not seen in DCPSPublication"
        assert ep[0].type_name == "sensor_msgs::msg::dds_::PointCloud2_"
        assert ep[0].qos[Policy.Userdata].data == f"typehash={hash_pc2};".encode()
        assert ep[0].qos[Policy.Reliability] != Policy.Reliability.BestEffort
        assert ep[0].qos[Policy.Liveliness] == Policy.Liveliness.Automatic(
            lease_duration=0x7FFFFFFFFFFFFFFF)
        remote = [s for s in parts.read(64) if s.key == ep[0].participant_key]
        assert remote and remote[0].qos[Policy.Userdata].data == b"enclave=/;"
        assert "/dds_test_talker" in nodes_seen
        assert "/dds_test_talker" not in ctx.discovered_nodes()  # it said goodbye
    finally:
        ctx.shutdown()


def test_best_effort_publisher_reliable_subscriber_is_refused_with_warning(caplog):
    """Like ROS 2: a reliable subscription never matches a best-effort publisher (nothing is
    delivered, a warning names RELIABILITY), while a best-effort subscription on the same
    topic gets the data."""
    domain = fresh_domain()
    ctx = DdsContext(domain_id=domain)
    try:
        reliable, best_effort = _Collect(), _Collect()
        with caplog.at_level(logging.WARNING, logger="lidar_registration.runtime.dds"):
            r = ctx.create_subscription(None, CLOUD_TYPE, "/dds_test/points", reliable,
                                        QoS.default())
            ctx.create_subscription(None, CLOUD_TYPE, "/dds_test/points", best_effort,
                                    QoS.sensor_data())
            proc = spawn(PUBLISHER + ["--count", "5", "--points", "1000", "--best-effort"],
                         domain)
            ctx.spin_until(lambda: len(best_effort.msgs) >= 5, 30)
            ctx.spin_until(lambda: False, 0.5)
            out = _finish(proc)
        assert len(best_effort.msgs) == 5, out
        assert reliable.msgs == []
        assert r.incompatible_count >= 1
        warnings = [rec.getMessage() for rec in caplog.records
                    if "incompatible QoS" in rec.getMessage()]
        assert any("'/dds_test/points'" in w and "RELIABILITY" in w for w in warnings), warnings
    finally:
        ctx.shutdown()


def test_late_joiner_gets_transient_local_map_only():
    """A subscription created after the map was published receives it when both sides are
    transient-local, and nothing on the volatile copy."""
    domain = fresh_domain()
    proc = spawn(node_cmd("dds_support:MapLatcher"), domain)
    ctx = None
    try:
        line = proc.stdout.readline()
        t_end = time.monotonic() + 30
        while "latched" not in line and time.monotonic() < t_end and line:
            line = proc.stdout.readline()
        latched = json.loads(line)
        time.sleep(1.0)  # published well before we exist
        ctx = DdsContext(domain_id=domain)
        tl, vol = _Collect(), _Collect()
        ctx.create_subscription(None, CLOUD_TYPE, "/map", tl, QoS.transient_local())
        ctx.create_subscription(None, CLOUD_TYPE, "/map_volatile", vol, QoS.default())
        assert ctx.spin_until(lambda: len(tl.msgs) >= 1, 15), "late joiner got no map"
        ctx.spin_until(lambda: False, 1.0)
        assert len(tl.msgs) == 1 and crc(tl.msgs[0]) == latched["crc32"]
        assert vol.msgs == []
        assert "/map_latcher" in ctx.discovered_nodes()
    finally:
        proc.send_signal(2)
        _finish(proc)
        if ctx is not None:
            ctx.shutdown()
    assert proc.returncode == 0
