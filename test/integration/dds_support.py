"""Helpers and tiny test nodes for the DDS integration tests (test_dds_*.py).

Everything stays on loopback: the backend's shipped config (interface lo, multicast off,
unicast peers on 127.0.0.1), a private ROS domain per test run, or a network namespace the
interop test creates itself.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np

from lidar_registration import msgs
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.runtime import Node, QoS

REPO_DIR = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
N_POINTS = 130_000
POINT_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                        "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})

_domain_counter = [0]


def fresh_domain() -> int:
    """A ROS domain id private to this test (no crosstalk with other runs on the machine)."""
    _domain_counter[0] += 1
    return 100 + (os.getpid() * 7 + _domain_counter[0] * 13) % 120


def reference_cloud_array(seq: int, n: int = N_POINTS) -> np.ndarray:
    """The cloud the Rust peer sends (``interop/src/main.rs: fill_cloud``), rebuilt here."""
    i = np.arange(n)
    a = np.zeros(n, POINT_DTYPE)
    a["x"] = np.float32(0.01) * i.astype(np.float32)
    a["y"] = np.float32(seq)
    a["z"] = np.float32(-0.001) * i.astype(np.float32)
    a["intensity"] = (i % 256).astype(np.float32)
    a["ring"] = (i % 16).astype(np.uint16)
    a["time"] = (np.float32(0.1) * i.astype(np.float32)) / np.float32(n)
    return a


def make_cloud(seq: int, n: int = N_POINTS, stamp_ns: int | None = None) -> object:
    """A 22-byte-a-point cloud with content that depends on ``seq`` (for checksums)."""
    rng = np.random.default_rng(seq)
    a = np.zeros(n, POINT_DTYPE)
    for f in ("x", "y", "z"):
        a[f] = rng.normal(0, 20, n).astype(np.float32)
    a["intensity"] = rng.uniform(0, 255, n).astype(np.float32)
    a["ring"] = rng.integers(0, 16, n).astype(np.uint16)
    a["time"] = np.linspace(0, 0.1, n, dtype=np.float32)
    stamp = 1_000_000_000 * 50 + seq * 100_000_000 if stamp_ns is None else stamp_ns
    return pc2.create_cloud_from_array(msgs.make_header(stamp, "lidar"), a)


def crc(cloud: object) -> int:
    return zlib.crc32(np.asarray(cloud.data, dtype=np.uint8).tobytes())


def env_for(domain: int, extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env.pop("CYCLONEDDS_URI", None)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(REPO_DIR)]
                                        + [p for p in [env.get("PYTHONPATH")] if p])
    env["PYTHONUNBUFFERED"] = "1"
    if extra:
        env.update(extra)
    return env


def spawn(args: list[str], domain: int, prefix: list[str] | None = None,
          extra_env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen((prefix or []) + args, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, env=env_for(domain, extra_env),
                            cwd=str(REPO_DIR), text=True)


def node_cmd(spec: str, *ros_args: str) -> list[str]:
    cmd = [sys.executable, "-m", "lidar_registration.cli", "node", spec]
    if ros_args:
        cmd += ["--ros-args", *ros_args]
    return cmd


def json_lines(text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return out


def wait_until(pred, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


# ----------------------------------------------------------------------------------------
# test nodes (run as processes with `lidar-registration node dds_support:Relay`)
# ----------------------------------------------------------------------------------------
class Relay(Node):
    """``in`` -> x + 1.0 -> ``out`` (same layout, same order); logs one JSON line per cloud:
    CRC of the input and of the output data, and whether the input matched the Rust peer's
    reference content."""

    NODE_NAME = "relay"

    def __init__(self, **kwargs) -> None:
        super().__init__("relay", **kwargs)
        self.pub = self.create_publisher(CLOUD_TYPE, "out", QoS.default())
        self.create_subscription(CLOUD_TYPE, "in", self.on_cloud, QoS.default())
        self.seen = 0

    def on_cloud(self, cloud) -> None:
        try:
            pc2.validate_cloud(cloud)
        except pc2.CloudError as e:
            self.inputs.rejected("in", e.reason, str(e))
            return
        arr = pc2.read_points(cloud).copy()
        ref = reference_cloud_array(self.seen, len(arr)) if len(arr) else None
        matches = bool(ref is not None and arr.dtype.names == ref.dtype.names
                       and all(np.array_equal(arr[f], ref[f]) for f in ref.dtype.names))
        arr["x"] += np.float32(1.0)
        out = pc2.create_cloud_from_array(cloud.header, arr)
        self.pub.publish(out)
        print(json.dumps({"event": "relay", "seq": self.seen, "in_crc32": crc(cloud),
                          "out_crc32": crc(out), "width": int(cloud.width),
                          "matches_reference": matches}), flush=True)
        self.seen += 1
        self.inputs.used("in")


class Counter(Node):
    """Counts clouds on ``in`` and prints their CRCs (liveness checks)."""

    NODE_NAME = "counter"

    def __init__(self, **kwargs) -> None:
        super().__init__("counter", **kwargs)
        self.create_subscription(CLOUD_TYPE, "in", self.on_cloud, QoS.default())

    def on_cloud(self, cloud) -> None:
        print(json.dumps({"event": "count", "crc32": crc(cloud)}), flush=True)
        self.inputs.used("in")


class MapLatcher(Node):
    """Publishes one transient-local ``map`` cloud at start and keeps it latched."""

    NODE_NAME = "map_latcher"

    def __init__(self, **kwargs) -> None:
        super().__init__("map_latcher", **kwargs)
        self.pub = self.create_publisher(CLOUD_TYPE, "map", QoS.transient_local())
        self.vol = self.create_publisher(CLOUD_TYPE, "map_volatile", QoS.default())
        cloud = make_cloud(7, 20_000)
        self.pub.publish(cloud)
        self.vol.publish(cloud)
        print(json.dumps({"event": "latched", "crc32": crc(cloud)}), flush=True)


def _publish_main(argv: list[str]) -> int:
    """``python dds_support.py publish``: publish ``--count`` clouds (``make_cloud``) on
    ``--topic`` once a subscriber matched, one JSON line each; ``--hold`` keeps it alive."""
    import argparse

    from lidar_registration.runtime.dds import DdsContext

    p = argparse.ArgumentParser()
    p.add_argument("--topic", default="/dds_test/points")
    p.add_argument("--count", type=int, default=10)
    p.add_argument("--points", type=int, default=N_POINTS)
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--best-effort", action="store_true")
    p.add_argument("--hold", type=float, default=1.0)
    p.add_argument("--match-timeout", type=float, default=15.0)
    a = p.parse_args(argv)
    ctx = DdsContext()

    class Talker(Node):
        def __init__(self, **kw) -> None:
            super().__init__("dds_test_talker", **kw)
            qos = QoS(reliable=not a.best_effort, depth=10)
            self.pub = self.create_publisher(CLOUD_TYPE, a.topic, qos)

    node = Talker(context=ctx)
    handle = node.pub._handle
    ctx.spin_until(lambda: handle.matched_count() > 0, a.match_timeout)
    print(json.dumps({"event": "matched", "count": handle.matched_count()}), flush=True)
    ctx.spin_once(0.3)
    t0 = time.monotonic()
    for i in range(a.count):
        cloud = make_cloud(i, a.points)
        node.pub.publish(cloud)
        print(json.dumps({"event": "tx", "seq": i, "crc32": crc(cloud)}), flush=True)
        ctx.spin_until(lambda: False, max(0.0, t0 + (i + 1) / a.rate - time.monotonic()))
    ctx.spin_until(lambda: False, a.hold)
    node.destroy_node()
    ctx.shutdown()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["publish"]:
        sys.exit(_publish_main(sys.argv[2:]))
    sys.exit(2)
