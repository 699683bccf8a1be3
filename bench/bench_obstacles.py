"""Obstacle detection speed: ground + grid + objects + tracking, on ray-cast scenes.

- 6 fused ``4layer`` frames (the paper's setting; target <= 10 ms);
- one ``vlp16`` sweep (target <= 10 ms);
- one 130,000-point cloud (an ``hdl64``-pattern sweep padded to 130,000; target <= 20 ms).

Each case: ``detect_obstacles`` (ground removal, elevation grid, components, boxes) then
``Tracker.update``; also the ground step alone and the full node path (PointCloud2 in,
markers/clouds/grid out), for information. Scenes: urban-like (road with curbs, parked
and moving cars, pedestrians, poles, façades). Times are the best of ``--repeat`` runs
(wall and process CPU: the machine is shared); the repeats go round-robin over the cases
and measurements, so that every best-of spans the whole run (a shared host's slow and
quiet phases last seconds, longer than one case's repeats).

Writes bench/results/bench_obstacles.json. Run: ``python -m bench.bench_obstacles``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import numpy as np

from bench import best_of as _best

TARGETS_MS = {"4layer_x6": 10.0, "vlp16": 10.0, "cloud_130k": 20.0}


def _scene(seed: int):
    from lidar_registration.obstacle_scenes import Box, Scene

    rng = np.random.default_rng(seed)
    boxes = []
    for x in np.arange(8.0, 48.0, 7.0):            # parked cars both sides
        boxes.append(Box(x + rng.uniform(-1, 1), -4.5, 4.5, 1.8, 1.5, label=1000 + len(boxes)))
        boxes.append(Box(x + rng.uniform(-1, 1), 4.5, 4.5, 1.8, 1.5, label=1000 + len(boxes)))
    boxes += [Box(18.0, 0.0, 4.5, 1.8, 1.5, label=1100), Box(30.0, -1.8, 4.5, 1.8, 1.6,
                                                                   yaw=0.1, label=1101)]
    for x in (12.0, 25.0, 37.0):                    # pedestrians, poles
        boxes.append(Box(x, 7.2, 0.5, 0.6, 1.75, label=1200 + int(x)))
        boxes.append(Box(x + 2.0, -6.2, 0.2, 0.2, 6.0, label=1))
    boxes += [Box(25.0, 10.5, 60.0, 1.0, 12.0, label=1), Box(25.0, -10.5, 60.0, 1.0, 12.0,
                                                               label=1)]
    return Scene(boxes=boxes, curb_y_m=5.5)


def main(argv=None) -> int:
    """Time the cases; print a table, write JSON."""
    from lidar_registration import msgs
    from lidar_registration.ground import GroundConfig, classify_ground
    from lidar_registration.msgs.pointcloud2 import create_cloud_from_array
    from lidar_registration.obstacle_scenes import PATTERNS
    from lidar_registration.obstacles import ObstacleDetectionConfig, detect_obstacles
    from lidar_registration.runtime.replay import ReplayContext
    from lidar_registration.tracking import Tracker

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args(argv)
    scene = _scene(0)
    cases = {}
    scans = [scene.scan("4layer", noise_m=0.03, seed=i) for i in range(6)]
    pts4 = np.vstack([f.points for f in scans])
    cases["4layer_x6"] = (pts4, "4layer", 6,
                          np.repeat(np.arange(6), [len(f.points) for f in scans]),
                          np.concatenate([f.ring for f in scans]))
    v16 = scene.scan("vlp16", noise_m=0.02)
    cases["vlp16"] = (v16.points, "vlp16", 1, None, v16.ring)
    h64 = scene.scan("hdl64", noise_m=0.02)
    reps = int(np.ceil(130_000 / len(h64.points)))
    big = np.vstack([h64.points] * reps)[:130_000] + np.random.default_rng(1).normal(
        0, 0.005, (130_000, 3))
    cases["cloud_130k"] = (big, "hdl64", 1, None, np.tile(h64.ring, reps)[:130_000])

    # every case's closures first, then the repeats round-robin over the cases and
    # measurements: each best-of spans the whole run, not one case's short window of a
    # shared machine's slow or quiet phase
    from lidar_registration.nodes.obstacle_detection import ObstacleDetectionNode

    setups = []
    for name, (pts, pattern, n_frames, age, ring) in cases.items():
        pts = pts.astype(np.float32)
        mode = "forward" if pattern == "4layer" else "360"
        cfg = ObstacleDetectionConfig(mode=mode, ground=GroundConfig(
            sensor_height_m=PATTERNS[pattern].height_m))
        tracker = Tracker(cfg.tracking)
        stamp = [1_700_000_000_000_000_000]

        def detect_and_track(pts=pts, cfg=cfg, tracker=tracker, n_frames=n_frames, age=age,
                             ring=ring, stamp=stamp):
            det = detect_obstacles(pts, cfg, n_frames=n_frames, point_age=age,
                                   point_ring=ring)
            stamp[0] += 100_000_000
            tracker.update(stamp[0], det.centers, det.sizes, det.yaws)
            return det

        def ground_only(pts=pts, cfg=cfg, ring=ring, age=age):
            return classify_ground(pts, cfg.ground, ring=ring, frame_index=age)

        # full node path on the replay backend (PointCloud2 in, four outputs)
        ctx = ReplayContext()
        node = ObstacleDetectionNode(context=ctx, parameter_overrides={
            "mode": mode, "ground.sensor_height_m": PATTERNS[pattern].height_m})
        dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")]
        if age is not None:
            dt.append(("age", "u1"))
        arr = np.zeros(len(pts), dtype=dt)
        arr["x"], arr["y"], arr["z"] = pts.T
        arr["ring"] = ring
        if age is not None:
            arr["age"] = age
        t_ns = [2_000_000_000_000_000_000]

        def node_path(arr=arr, ctx=ctx, t_ns=t_ns):
            t_ns[0] += 100_000_000
            ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
                       create_cloud_from_array(msgs.make_header(t_ns[0], "lidar"), arr), t_ns[0])

        det = detect_and_track()
        node_path()
        setups.append((name, pts, n_frames, det, node, detect_and_track, ground_only,
                       node_path))
    best = {s[0]: [np.inf, np.inf, np.inf, np.inf] for s in setups}   # wall, cpu, ground, node
    for i in range(args.repeat):
        for name, _p, _n, _d, _node, detect_and_track, ground_only, node_path in setups:
            b = best[name]
            wall, cpu = _best(detect_and_track, 1)
            b[0], b[1] = min(b[0], wall), min(b[1], cpu)
            b[2] = min(b[2], _best(ground_only, 1)[0])
            if i % 3 == 0:
                b[3] = min(b[3], _best(node_path, 1)[0])
    rows = []
    for name, pts, n_frames, det, _node, *_ in setups:
        wall, cpu, g_wall, n_wall = best[name]
        rows.append({"case": name, "points": int(len(pts)), "fused_frames": n_frames,
                     "objects": det.n_objects, "detect_track_ms": round(wall, 2),
                     "detect_track_cpu_ms": round(cpu, 2), "ground_ms": round(g_wall, 2),
                     "node_path_ms": round(n_wall, 2), "target_ms": TARGETS_MS[name],
                     "met": bool(wall <= TARGETS_MS[name])})
    out = pathlib.Path(__file__).resolve().parent / "results" / "bench_obstacles.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    load = round(os.getloadavg()[0], 2)     # the machine may be shared: say how loaded
    out.write_text(json.dumps({"bench": "obstacles", "repeat": args.repeat,
                               "load_avg_1min": load, "cases": rows}, indent=2))
    print(f"{'case':<12}{'points':>8}{'objs':>6}{'det+trk ms':>12}{'cpu ms':>8}"
          f"{'ground ms':>11}{'node ms':>9}{'target':>8}  met")
    for r in rows:
        print(f"{r['case']:<12}{r['points']:>8}{r['objects']:>6}{r['detect_track_ms']:>12.2f}"
              f"{r['detect_track_cpu_ms']:>8.2f}{r['ground_ms']:>11.2f}{r['node_path_ms']:>9.2f}"
              f"{r['target_ms']:>8.1f}  {'yes' if r['met'] else 'no'}")
    print(f"load average (1 min) {load}")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
