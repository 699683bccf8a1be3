"""DDS transport and per-stage latency: 130,000-point clouds at 10 Hz through a chain of node
processes on loopback (Cyclone DDS backend, shipped config, reliable QoS).

    bench process --/bench/in--> relay_a (process) --/bench/mid--> relay_b (process)
                  --/bench/out--> bench process

Each relay is a light node (deserialise, x += 1 with numpy, build the cloud, serialise,
publish). Measured per hop: transport latency (receive time - the writer's source
timestamp) and stage latency (a stage's output published - its input published: one
transport + the node's time); loss = clouds missing at the end of the chain. Goal: zero loss, stage
p95 <= 50 ms. Writes bench/results/bench_dds.json.

Run: ``python -m bench.bench_dds [--count 100] [--rate 10] [--points 130000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

from lidar_registration.runtime import Node, QoS

CLOUD = "sensor_msgs/msg/PointCloud2"
REPO = pathlib.Path(__file__).resolve().parents[1]


class BenchRelay(Node):
    """``in`` -> x + 1 -> ``out`` (same layout and header)."""

    NODE_NAME = "bench_relay"

    def __init__(self, **kwargs) -> None:
        super().__init__("bench_relay", **kwargs)
        self.pub = self.create_publisher(CLOUD, "out", QoS.default())
        self.create_subscription(CLOUD, "in", self.on_cloud, QoS.default())

    def on_cloud(self, cloud) -> None:
        from lidar_registration.msgs import pointcloud2 as pc2

        arr = pc2.read_points(cloud).copy()
        arr["x"] += np.float32(1.0)
        self.pub.publish(pc2.create_cloud_from_array(cloud.header, arr))
        self.inputs.used("in")


def _cloud(seq: int, n: int):
    from lidar_registration import msgs
    from lidar_registration.msgs import pointcloud2 as pc2

    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                   "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    a = np.zeros(n, dt)
    rng = np.random.default_rng(seq)
    a["x"], a["y"], a["z"] = (rng.normal(0, 20, (3, n)).astype(np.float32))
    a["time"] = np.linspace(0, 0.1, n, dtype=np.float32)
    return pc2.create_cloud_from_array(msgs.make_header(seq * 100_000_000 + 1, "lidar"), a)


def _stats(v: list[float]) -> dict:
    if not v:
        return {"n": 0}
    a = np.asarray(v)
    return {"n": len(a), "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2),
            "max_ms": round(float(a.max()), 2), "mean_ms": round(float(a.mean()), 2)}


def main(argv=None) -> int:
    """Run the chain, print a table, write JSON."""
    from lidar_registration import msgs
    from lidar_registration.runtime.dds import DdsContext

    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--points", type=int, default=130_000)
    ap.add_argument("--domain", type=int, default=150 + os.getpid() % 50)
    args = ap.parse_args(argv)

    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain), PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([str(REPO)] + [p for p in [os.environ.get(
                   "PYTHONPATH")] if p]))
    env.pop("CYCLONEDDS_URI", None)
    relays = []
    for name, src, dst in (("relay_a", "/bench/in", "/bench/mid"),
                           ("relay_b", "/bench/mid", "/bench/out")):
        relays.append(subprocess.Popen(
            [sys.executable, "-m", "lidar_registration.cli", "node", "bench.bench_dds:BenchRelay",
             "--ros-args", "-r", f"__node:={name}", "-r", f"in:={src}", "-r", f"out:={dst}"],
            env=env, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT))
    ctx = DdsContext(domain_id=args.domain)
    sent_ns: dict[int, int] = {}
    recv: dict[str, dict[int, tuple[int, int]]] = {"/bench/mid": {}, "/bench/out": {}}

    def on(topic):
        def cb(data: bytes, source_ns: int) -> None:
            now = time.time_ns()
            # header stamp identifies the cloud: sec, nanosec right after the CDR header
            sec = int.from_bytes(data[4:8], "little", signed=True)
            nsec = int.from_bytes(data[8:12], "little")
            seq = (sec * 1_000_000_000 + nsec) // 100_000_000
            recv[topic][seq] = (now, source_ns)
        return cb

    for topic in recv:
        ctx.create_raw_subscription(None, CLOUD, topic, on(topic), QoS.default())
    pub = ctx.create_publisher(None, CLOUD, "/bench/in", QoS.default())
    try:
        if not ctx.spin_until(lambda: pub.matched_count() >= 1
                              and len(ctx.discovered_nodes()) >= 2, 60):
            raise RuntimeError("relays did not come up")
        ctx.spin_until(lambda: False, 1.5)
        clouds = [_cloud(i, args.points) for i in range(min(args.count, 10))]
        serialize_ms = []
        t0 = time.monotonic()
        for i in range(args.count):
            cloud = clouds[i % len(clouds)]
            cloud = type(cloud)(header=msgs.make_header(i * 100_000_000 + 1, "lidar"),
                                height=cloud.height, width=cloud.width, fields=cloud.fields,
                                is_bigendian=False, point_step=cloud.point_step,
                                row_step=cloud.row_step, data=cloud.data, is_dense=True)
            ts = time.perf_counter()
            data = msgs.serialize(cloud, CLOUD)
            serialize_ms.append((time.perf_counter() - ts) * 1e3)
            sent_ns[i] = time.time_ns()
            pub.write(data, timestamp_ns=sent_ns[i])
            ctx.spin_until(lambda: False, max(0.0, t0 + (i + 1) / args.rate - time.monotonic()))
        ctx.spin_until(lambda: len(recv["/bench/out"]) >= args.count, 10)
    finally:
        for p in relays:
            p.send_signal(2)
        for p in relays:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        ctx.shutdown()

    mid, out = recv["/bench/mid"], recv["/bench/out"]
    result = {
        "points": args.points, "rate_hz": args.rate, "sent": args.count,
        "received_mid": len(mid), "received_out": len(out),
        "lost_end_to_end": args.count - len(out),
        "transport_hop": _stats([(t - s) * 1e-6 for d in (mid, out) for t, s in d.values()]),
        # a stage: its input published -> its output published (input transport + node)
        "stage_relay_a": _stats([(mid[i][1] - sent_ns[i]) * 1e-6 for i in mid]),
        "stage_relay_b": _stats([(out[i][1] - mid[i][1]) * 1e-6 for i in out if i in mid]),
        "end_to_end": _stats([(out[i][0] - sent_ns[i]) * 1e-6 for i in out]),
        "serialize_ms": _stats(serialize_ms),
        "goal": "zero loss, stage p95 <= 50 ms",
    }
    path = REPO / "bench" / "results" / "bench_dds.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    print(f"{'metric':<18} {'n':>5} {'p50 ms':>8} {'p95 ms':>8} {'max ms':>8}")
    for k in ("transport_hop", "stage_relay_a", "stage_relay_b", "end_to_end", "serialize_ms"):
        s = result[k]
        print(f"{k:<18} {s.get('n', 0):>5} {s.get('p50_ms', float('nan')):>8} "
              f"{s.get('p95_ms', float('nan')):>8} {s.get('max_ms', float('nan')):>8}")
    print(f"sent {args.count}, received mid {len(mid)}, out {len(out)}, "
          f"lost {result['lost_end_to_end']}")
    return 0


STAGES = (("motion_correction", "/points", "/points/deskewed"),
          ("temporal_fusion", "/points/deskewed", "/points/fused"),
          ("obstacle_detection", "/points/fused", "/points/obstacles"),
          ("georeference", "/points", "/points/georeferenced"))


def _cloud_times(path) -> dict[str, dict[int, tuple[int, int]]]:
    """``{topic: {header_stamp_ns: (publish_time_ns, log_time_ns)}}`` of the clouds in an
    MCAP written by ``record`` (publish time = the writer's source timestamp)."""
    from mcap.reader import make_reader

    out: dict[str, dict[int, tuple[int, int]]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is None or schema.name != CLOUD:
                continue
            d = message.data
            stamp = (int.from_bytes(d[4:8], "little", signed=True) * 1_000_000_000
                     + int.from_bytes(d[8:12], "little"))
            out.setdefault(channel.topic, {})[stamp] = (message.publish_time, message.log_time)
    return out


def graph_main(args) -> int:
    """play (hdl64 drive, ~130k points a scan, 10 Hz) -> the suite's nodes as processes ->
    record; per-stage latency from the recorded source timestamps, loss per topic."""
    import importlib.util
    import tempfile

    from lidar_registration.commands.node import NODE_NAMES

    nodes = [n for n in NODE_NAMES
             if importlib.util.find_spec(f"lidar_registration.nodes.{n}") is not None]
    cli = [sys.executable, "-m", "lidar_registration.cli"]
    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain))
    env.pop("CYCLONEDDS_URI", None)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        subprocess.run(cli + ["simulate", "--scenario", "urban", "--sensor", "hdl64",
                              "--horizontal-resolution", str(args.resolution), "--duration",
                              str(args.duration), "--out", str(tmp / "sim")],
                       check=True, capture_output=True, cwd=str(REPO))
        drive = tmp / "sim" / "drive.mcap"
        live = tmp / "live.mcap"
        launch = subprocess.Popen(cli + ["launch", "--nodes", ",".join(nodes),
                                         "--use-sim-time"], env=env, cwd=str(REPO),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        record = subprocess.Popen(cli + ["record", "-a", "-o", str(live)], env=env,
                                  cwd=str(REPO), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.STDOUT)
        try:
            subprocess.run(cli + ["play", str(drive), "--clock", "--rate", str(args.rate / 10),
                                  "--wait-for", "/points=2", "--delay", "2", "--linger", "3"],
                           env=env, cwd=str(REPO), check=True, capture_output=True,
                           timeout=600)
            time.sleep(2)
        finally:
            launch.send_signal(2)
            launch.wait(timeout=60)
            record.send_signal(2)
            record.wait(timeout=60)
        bag = _cloud_times_bag(drive)
        rec = _cloud_times(live)
    n_points = bag.pop("_points")
    result = {"nodes": nodes, "points_per_cloud": n_points, "rate_hz": args.rate,
              "clouds_in_bag": len(bag["/points"]), "received": {
                  t: len(v) for t, v in rec.items()}, "stages": {}}
    for name, src, dst in STAGES:
        a, b = rec.get(src, {}), rec.get(dst, {})
        if name not in nodes or not b:
            continue
        # an output belongs to the newest input stamped at or before it (motion_correction
        # stamps its output at the sweep's target time, the others keep the stamp)
        in_stamps = np.asarray(sorted(a), dtype=np.int64)
        lat = []
        for s_out, (pub_out, _log) in b.items():
            k = int(np.searchsorted(in_stamps, s_out, side="right")) - 1
            if k >= 0 and s_out - in_stamps[k] < 100_000_000:
                lat.append((pub_out - a[int(in_stamps[k])][0]) * 1e-6)
        result["stages"][name] = dict(
            _stats(lat),
            input=src, output=dst, inputs_recorded=len(a), outputs=len(b))
    result["transport_to_recorder"] = _stats(
        [(lt - pt) * 1e-6 for v in rec.values() for pt, lt in v.values()])
    path = REPO / "bench" / "results" / "bench_dds_graph.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    print(f"{n_points} points a cloud, {result['clouds_in_bag']} clouds at {args.rate} Hz; "
          f"nodes: {', '.join(nodes)}")
    print(f"{'stage':<20} {'in':>4} {'out':>4} {'p50 ms':>8} {'p95 ms':>8} {'max ms':>8}")
    for name, s in result["stages"].items():
        print(f"{name:<20} {s['inputs_recorded']:>4} {s['outputs']:>4} "
              f"{s.get('p50_ms', float('nan')):>8} {s.get('p95_ms', float('nan')):>8} "
              f"{s.get('max_ms', float('nan')):>8}")
    s = result["transport_to_recorder"]
    print(f"{'transport->record':<20} {'':>4} {s['n']:>4} {s['p50_ms']:>8} {s['p95_ms']:>8} "
          f"{s['max_ms']:>8}")
    return 0


def _cloud_times_bag(path) -> dict:
    from lidar_registration.io.bags import BagReader

    out: dict = {"/points": {}}
    n = 0
    for m in BagReader(path).messages(topics=["/points"]):
        c = m.message()
        from lidar_registration import msgs

        out["/points"][msgs.stamp_to_ns(c.header.stamp)] = m.log_time_ns
        n = int(c.width) * int(c.height)
    out["_points"] = n
    return out


def cli_main(argv=None) -> int:
    """``--graph``: the suite's nodes; default: the relay chain."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--graph" in argv:
        argv.remove("--graph")
        ap = argparse.ArgumentParser()
        ap.add_argument("--duration", type=float, default=5.0)
        ap.add_argument("--rate", type=float, default=10.0, help="cloud rate (bag is 10 Hz)")
        ap.add_argument("--resolution", type=float, default=0.17,
                        help="hdl64 horizontal resolution (0.17 deg: ~130k points)")
        ap.add_argument("--domain", type=int, default=150 + os.getpid() % 50)
        return graph_main(ap.parse_args(argv))
    return main(argv)


if __name__ == "__main__":
    raise SystemExit(cli_main())
