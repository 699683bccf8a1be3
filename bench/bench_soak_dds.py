"""Soak through the DDS graph: 20 Hz x 130,000-point clouds into the five node processes.

The live path (``lidar-registration node NAME`` per node, Cyclone DDS on loopback with the
shipped config, wall-clock stamps): this process publishes the soak stream of
bench/bench_soak.py (laps of a circle in a static ring world: IMU 200 Hz, GNSS fix and
velocity 10 Hz, wheel odometry 50 Hz, clouds of 130,000 points at 20 Hz, /tf_static) and
listens to the graph's outputs and /diagnostics. Every ``--sample-s`` seconds it samples,
per node process, RSS (``/proc/PID/status`` VmRSS) and open file descriptors
(``/proc/PID/fd``); from /diagnostics each node's accounting (received / used / rejected
/ pending) and its wait queues; and, per output topic, how many messages arrived and
their latency (the output's source timestamp, i.e. when the node published it, minus the
wall time the source cloud was published). The clouds of one lap are generated and
serialised before the start and re-stamped on every lap (the poses repeat exactly), so
the source costs a copy per cloud, not a simulation.

A node slower than 20 Hz keeps up by the ROS 2 rules: its SensorDataQoS input keeps the
newest few samples and the middleware drops the rest (counted here as published minus
received). What must hold: no growing backlog (queues and latency flat), RSS bounded,
no leaked descriptors, every received message accounted for.

    python -m bench.bench_soak_dds [--minutes 10] [--points 130000] [--rate-hz 20]

Writes ``bench/results/soak_dds.json`` (with the curves) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from bench import bench_soak
from bench.bench_soak import Stream, World, proc_status

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
NODES = ("georeference", "motion_correction", "temporal_fusion", "obstacle_detection",
         "map_building")
#: output topic -> the node that publishes it
OUTPUTS = {"/points/georeferenced": "georeference", "/points/deskewed": "motion_correction",
           "/points/fused": "temporal_fusion", "/points/obstacles": "obstacle_detection",
           "/odometry/mapped": "map_building"}
OUTPUT_TYPES = {"/odometry/mapped": "nav_msgs/msg/Odometry"}
CLOUD = "sensor_msgs/msg/PointCloud2"


def _header_stamp_ns(cdr: bytes) -> int:
    """The header stamp right after the 4-byte CDR encapsulation (every stamped type)."""
    return (int.from_bytes(cdr[4:8], "little", signed=True) * 1_000_000_000
            + int.from_bytes(cdr[8:12], "little"))


def _latencies_ms(arr: list[tuple[int, int]], sent_wall: dict[int, int]) -> list[float]:
    """Per output (published wall ns, header stamp): published - the wall time its source
    cloud was sent; the source is the newest cloud stamped at or before the output within
    one 100 ms (motion_correction stamps its output at the sweep's end, the others keep
    the cloud's stamp)."""
    if not arr or not sent_wall:
        return []
    stamps = np.fromiter(sorted(sent_wall), np.int64)
    out = []
    for pub_ns, stamp in arr:
        k = int(np.searchsorted(stamps, stamp, side="right")) - 1
        if k >= 0 and stamp - stamps[k] < 100_000_000:
            out.append((pub_ns - sent_wall[int(stamps[k])]) * 1e-6)
    return out


def _stats(v) -> dict:
    a = np.asarray(v, float)
    if not len(a):
        return {"n": 0}
    return {"n": int(len(a)), "p50_ms": round(float(np.percentile(a, 50)), 1),
            "p95_ms": round(float(np.percentile(a, 95)), 1),
            "max_ms": round(float(a.max()), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="wall time of the soak")
    ap.add_argument("--points", type=int, default=130_000)
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--nodes", default=",".join(NODES))
    ap.add_argument("--radius", type=float, default=20.0, help="lap radius (m)")
    ap.add_argument("--domain", type=int, default=120 + os.getpid() % 60)
    ap.add_argument("--out", default=str(RESULTS / "soak_dds.json"))
    args = ap.parse_args(argv)
    nodes = [n for n in args.nodes.split(",") if n]

    from lidar_registration import msgs
    from lidar_registration.commands.launch import node_command
    from lidar_registration.runtime import Node, QoS
    from lidar_registration.runtime.dds import DdsContext

    env = dict(os.environ, ROS_DOMAIN_ID=str(args.domain), PYTHONUNBUFFERED="1")
    env.pop("CYCLONEDDS_URI", None)  # the shipped loopback config
    logs = Path(args.out).with_suffix(".logs")
    logs.mkdir(parents=True, exist_ok=True)
    procs = {}
    for name in nodes:
        cmd = node_command(name, str(REPO / "config" / "params.yaml"), False, [],
                           str(logs / "products"), "warning")
        procs[name] = subprocess.Popen(cmd, env=env, cwd=str(REPO),
                                       stdout=open(logs / f"{name}.log", "w"),
                                       stderr=subprocess.STDOUT)

    ctx = DdsContext(domain_id=args.domain)
    src = Node("soak_source", context=ctx)
    pubs = {t: src.create_publisher(ty, t, QoS.sensor_data(q)) for t, ty, q in (
        ("imu/data", "sensor_msgs/msg/Imu", 50),
        ("gnss/fix", "sensor_msgs/msg/NavSatFix", 10),
        ("gnss/vel", "geometry_msgs/msg/TwistWithCovarianceStamped", 10))}
    # reliable: matches the nodes' reliable and best-effort odometry subscriptions alike
    pubs["odom"] = src.create_publisher("nav_msgs/msg/Odometry", "odom", QoS.default(50))
    sweep = 1.0 / args.rate_hz
    # one lap is a whole number of sweeps, so the clouds of lap 1 serve every lap
    # (re-stamped): the world is static and the poses repeat exactly
    n_lap = round(2 * math.pi * args.radius / (bench_soak.SPEED_MPS * sweep))
    bench_soak.RADIUS_M = args.radius
    bench_soak.SPEED_MPS = 2 * math.pi * args.radius / (n_lap * sweep)
    print(f"generating one lap: {n_lap} clouds of {args.points} points "
          f"(radius {args.radius} m, {bench_soak.SPEED_MPS:.2f} m/s)", flush=True)
    T0 = time.time_ns()
    stream = Stream(World(), T0, args.points, sweep)
    g0 = time.perf_counter()
    lap = [bytearray(msgs.serialize(stream.cloud(k * sweep), CLOUD)) for k in range(n_lap)]
    gen_s = time.perf_counter() - g0
    T0 = stream.T0_ns = time.time_ns()  # data time starts now
    cloud_writer = ctx.create_publisher(None, CLOUD, "/points", QoS.sensor_data(5))
    sent_wall: dict[int, int] = {}   # cloud stamp -> wall ns published
    arrivals: dict[str, list[tuple[int, int]]] = {t: [] for t in OUTPUTS if
                                                  OUTPUTS[t] in nodes}
    diag: dict[str, dict[str, str]] = {}

    def on_output(topic):
        def cb(data: bytes, source_ns: int) -> None:
            # the writer's source timestamp: when the node published it (independent of
            # when this process gets round to taking it)
            arrivals[topic].append((source_ns, _header_stamp_ns(data)))
        return cb

    for topic in arrivals:
        ctx.create_raw_subscription(None, OUTPUT_TYPES.get(topic, CLOUD), topic,
                                    on_output(topic), QoS.sensor_data(10))

    def on_diag(msg) -> None:
        for st in msg.status:
            diag[st.name] = {kv.key: kv.value for kv in st.values}

    src.create_subscription("diagnostic_msgs/msg/DiagnosticArray", "/diagnostics", on_diag,
                            QoS.default(50))
    ok = ctx.spin_until(lambda: all(len([n for n in ctx.discovered_nodes() if name in n])
                                    for name in nodes), 90)
    if not ok:
        print("not all nodes came up:", ctx.discovered_nodes())
    ctx.spin_until(lambda: False, 2.0)
    src.static_tf_broadcaster().send(np.eye(4), "base_link", "lidar", T0)

    samples = []
    t_imu = t_fix = t_odom = 0.0
    t_cloud = 0.0
    n_sent = {t: 0 for t in pubs}
    n_sent["points"] = 0
    wall0 = time.monotonic()
    next_sample = 0.0
    duration = args.minutes * 60.0

    def sample(now_s: float) -> None:
        row = {"wall_s": round(now_s, 1), "clouds_sent": n_sent["points"]}
        for name, p in procs.items():
            rss, fds = proc_status(p.pid)
            d = diag.get(name, {})
            row[name] = {"rss_mb": round(rss, 1), "fds": fds, "alive": p.poll() is None,
                         **{k: d[k] for k in d if k.startswith("input ") or k in (
                             "clouds_waiting", "pending", "map_points", "update_ms")}}
        for topic, arr in arrivals.items():
            recent = _latencies_ms(arr[-20:], sent_wall)
            row[topic] = {"received": len(arr),
                          "latency_recent_p50_ms": round(float(np.median(recent)), 1)
                          if recent else None}
        samples.append(row)
        print(f"  {row['wall_s']:6.0f} s sent {row['clouds_sent']:5d}  " + "  ".join(
            f"{n[:8]} {row[n]['rss_mb']:.0f}MB/{row[n]['fds']}fd" for n in procs) + "  "
            + "  ".join(f"{t.rsplit('/', 1)[-1]} {v['received']}"
                        f"@{v['latency_recent_p50_ms']}ms" for t, v in
                        ((t, row[t]) for t in arrivals)), flush=True)

    try:
        while True:
            now = time.monotonic() - wall0
            if now >= duration:
                break
            while t_imu <= now:
                pubs["imu/data"].publish(stream.imu(t_imu))
                n_sent["imu/data"] += 1
                t_imu += 0.005
            while t_fix <= now:
                pubs["gnss/fix"].publish(stream.fix(t_fix))
                pubs["gnss/vel"].publish(stream.vel(t_fix))
                n_sent["gnss/fix"] += 1
                n_sent["gnss/vel"] += 1
                t_fix += 0.1
            while t_odom <= now:
                pubs["odom"].publish(stream.odom(t_odom))
                n_sent["odom"] += 1
                t_odom += 0.02
            if t_cloud + sweep <= now:  # the sweep is over: publish it
                k = round(t_cloud / sweep)
                data = lap[k % n_lap]
                stamp_ns = T0 + round(t_cloud * 1e9)
                data[4:8] = (stamp_ns // 1_000_000_000).to_bytes(4, "little", signed=True)
                data[8:12] = (stamp_ns % 1_000_000_000).to_bytes(4, "little")
                sent_wall[stamp_ns] = time.time_ns()
                cloud_writer.write(data)
                n_sent["points"] += 1
                t_cloud += sweep
                if now - t_cloud > 1.0:  # the publisher fell behind: skip, say so
                    skipped = int((now - t_cloud) / sweep)
                    t_cloud += skipped * sweep
                    n_sent.setdefault("points_skipped_by_source", 0)
                    n_sent["points_skipped_by_source"] += skipped
            if now >= next_sample:
                sample(now)
                next_sample = now + args.sample_s
            nxt = min(t_imu, t_fix, t_odom, t_cloud + sweep)
            # always take what arrived (outputs, diagnostics), even when behind schedule
            ctx.spin_once(min(0.05, max(0.0, nxt - (time.monotonic() - wall0))))
        ctx.spin_until(lambda: False, 5.0)  # drain
        sample(time.monotonic() - wall0)
    finally:
        for p in procs.values():
            p.send_signal(2)
        codes = {}
        for name, p in procs.items():
            try:
                codes[name] = p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = "killed"
        ctx.shutdown()

    wall = samples[-1]["wall_s"]
    result = {"config": {"minutes": args.minutes, "points": args.points,
                         "rate_hz": args.rate_hz, "nodes": nodes, "path": "DDS graph "
                         "(one process per node, loopback, shipped cyclonedds.xml)"},
              "wall_s": wall, "sent": n_sent, "exit_codes": codes,
              "lap_generation_s": round(gen_s, 1), "lap_clouds": n_lap, "nodes": {}, "outputs": {},
              "samples": samples}
    half = len(samples) // 2
    for name in procs:
        rss = np.array([s[name]["rss_mb"] for s in samples], float)
        fds = [s[name]["fds"] for s in samples]
        last = samples[-1][name]
        result["nodes"][name] = {
            "rss_mb": {"first": float(rss[0]), "end": float(np.nanmax(rss[-1:])),
                       "max": float(np.nanmax(rss)),
                       "second_half_growth": float(np.nanmax(rss[half:])
                                                   - np.nanmin(rss[half:]))},
            "fds": {"first": fds[0], "end": fds[-1], "max": max(fds)},
            "alive_throughout": all(s[name]["alive"] for s in samples),
            "accounting_end": {k: v for k, v in last.items() if k.startswith("input ")}}
    for topic, arr in arrivals.items():
        lat = _latencies_ms(arr, sent_wall)
        q = len(lat) // 4
        result["outputs"][topic] = {
            "received": len(arr), "rate_hz": round(len(arr) / max(wall, 1e-9), 2),
            "latency": _stats(lat),
            "latency_first_quarter": _stats(lat[:q]), "latency_last_quarter": _stats(lat[-q:])
            if q else {"n": 0}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"\nDDS soak: {wall:.0f} s, {n_sent['points']} clouds of {args.points} points sent "
          f"({n_sent['points'] / max(wall, 1e-9):.1f} Hz)")
    print(f"{'node':20s} {'RSS first/end/max MB':>22s} {'2nd-half growth':>16s} "
          f"{'fds first/end/max':>18s}")
    for name, v in result["nodes"].items():
        r, f = v["rss_mb"], v["fds"]
        print(f"{name:20s} {r['first']:6.0f}/{r['end']:6.0f}/{r['max']:6.0f}     "
              f"{r['second_half_growth']:12.1f} {f['first']:8d}/{f['end']}/{f['max']}")
    print(f"{'output':24s} {'received':>8s} {'Hz':>6s} {'lat p50 first/last quarter ms':>32s}")
    for topic, v in result["outputs"].items():
        a, b = v["latency_first_quarter"], v["latency_last_quarter"]
        print(f"{topic:24s} {v['received']:8d} {v['rate_hz']:6.2f} "
              f"{a.get('p50_ms', float('nan')):>15} / {b.get('p50_ms', float('nan'))}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
