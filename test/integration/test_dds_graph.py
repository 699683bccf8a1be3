"""The node graph as separate processes over DDS on a simulated drive: ``play --clock`` ->
``launch`` (the suite's nodes, use_sim_time) -> ``record``, compared with the in-process
replay (``process``) of the same bag.

What must hold: the input clouds cross play -> DDS -> record byte-identical and complete
(reliable QoS); each node's output clouds are recorded, and where live and replay processed
a cloud with the same inputs the results are byte-identical. Differences come from timing
only (a live node may process a cloud before a late IMU/GNSS sample arrives; an overloaded
best-effort subscriber drops clouds), and are reported, not hidden.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time

import pytest

pytest.importorskip("cyclonedds")

from dds_support import REPO_DIR, env_for, fresh_domain  # noqa: E402

from lidar_registration import msgs  # noqa: E402
from lidar_registration.commands.node import NODE_NAMES  # noqa: E402
from lidar_registration.io.bags import BagReader  # noqa: E402

pytestmark = pytest.mark.slow
CLI = [sys.executable, "-m", "lidar_registration.cli"]


def _clouds(path) -> dict[str, dict[int, bytes]]:
    out: dict[str, dict[int, bytes]] = {}
    for m in BagReader(path).messages():
        if m.typename == "sensor_msgs/msg/PointCloud2":
            c = m.message()
            out.setdefault(m.topic, {})[msgs.stamp_to_ns(c.header.stamp)] = bytes(c.data)
    return out


def test_play_nodes_record_matches_replay(tmp_path):
    nodes = [n for n in NODE_NAMES
             if importlib.util.find_spec(f"lidar_registration.nodes.{n}") is not None]
    if "motion_correction" not in nodes:
        pytest.skip("motion_correction node not available yet")
    bag = tmp_path / "sim"
    sim = subprocess.run(CLI + ["simulate", "--scenario", "urban", "--sensor", "vlp16",
                                "--duration", "3", "--out", str(bag)],
                         capture_output=True, text=True, timeout=240, cwd=str(REPO_DIR))
    assert sim.returncode == 0, sim.stderr[-2000:]
    drive = bag / "drive.mcap"
    replay = subprocess.run(CLI + ["process", str(drive), "--nodes", ",".join(nodes), "--out",
                                   str(tmp_path / "replay"), "--no-report", "--no-progress",
                                   "--record-all"],  # every deskewed cloud, to compare
                            capture_output=True, text=True, timeout=300, cwd=str(REPO_DIR))
    assert replay.returncode == 0, replay.stderr[-2000:]

    domain = fresh_domain()
    env = env_for(domain)
    live = tmp_path / "live.mcap"
    launch = subprocess.Popen(CLI + ["launch", "--nodes", ",".join(nodes), "--use-sim-time"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=env, cwd=str(REPO_DIR))
    record = subprocess.Popen(CLI + ["record", "-a", "-o", str(live)], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, env=env, cwd=str(REPO_DIR))
    try:
        play = subprocess.run(CLI + ["play", str(drive), "--clock", "--rate", "0.5",
                                     "--wait-for", "/points=2", "--wait-for", "/imu/data=2",
                                     "--delay", "2", "--linger", "5"],
                              capture_output=True, text=True, timeout=120, env=env,
                              cwd=str(REPO_DIR))
        assert play.returncode == 0, play.stdout + play.stderr
        time.sleep(3)
    finally:
        launch.send_signal(2)
        launch_out, _ = launch.communicate(timeout=60)
        record.send_signal(2)
        record_out, _ = record.communicate(timeout=60)
    assert launch.returncode == 0, launch_out[-3000:]
    assert record.returncode == 0, record_out[-3000:]

    bag_clouds = _clouds(drive)
    want, got = _clouds(tmp_path / "replay" / "output.mcap"), _clouds(live)
    # the wire path: every input cloud recorded, bit-identical
    assert got["/points"] == bag_clouds["/points"], record_out
    report = []
    for topic in ("/points/deskewed", "/points/fused", "/points/georeferenced"):
        if topic not in want:
            continue
        common = set(want[topic]) & set(got.get(topic, {}))
        same = sum(want[topic][s] == got[topic][s] for s in common)
        report.append(f"{topic}: replay {len(want[topic])}, live {len(got.get(topic, {}))}, "
                      f"identical {same}")
    detail = "\n".join(report) + "\n" + launch_out[-3000:]
    # motion_correction: reliable output, every cloud, and (same inputs) the same result
    deskewed_live = got.get("/points/deskewed", {})
    assert set(deskewed_live) == set(want["/points/deskewed"]), detail
    same = sum(want["/points/deskewed"][s] == deskewed_live[s] for s in deskewed_live)
    assert same >= len(deskewed_live) // 2, detail
    print(detail)
