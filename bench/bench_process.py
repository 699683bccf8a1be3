"""End-to-end benchmark of ``lidar-registration process``.

For a simulated urban drive per sensor (vlp16, hdl64; 30 s by default), run the
real command as a subprocess (start-up included) and report: wall time, replay
speed as a multiple of real time, per-node time per scan (callback means from
``summary.json``), and peak RSS (``resource.getrusage`` of the child).

    python -m bench.bench_process [--duration 30] [--sensors vlp16,hdl64]

Writes ``bench/results/process.json``. Drives are cached in
``~/.cache/lidar_registration/bench`` (same seed -> same drive).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / \
    "lidar_registration" / "bench"


def make_drive(sensor: str, duration: float, seed: int = 11) -> Path:
    out = CACHE / f"urban_{sensor}_{int(duration)}s_seed{seed}"
    if (out / "metadata.yaml").exists():
        return out
    subprocess.run([sys.executable, "-m", "lidar_registration.cli", "simulate",
                    "--scenario", "urban", "--sensor", sensor, "--duration", str(duration),
                    "--seed", str(seed), "--gnss-grade", "rtk", "--out", str(out)],
                   check=True)
    return out


def _tree_rss_mb(pid: int) -> float:
    """RSS of a process and its descendants (MB), from /proc."""
    children: dict[int, list[int]] = {}
    rss: dict[int, float] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            children.setdefault(int(fields[1]), []).append(int(d.name))
            rss[int(d.name)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except (OSError, ValueError, IndexError):
            continue
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0.0)
        todo.extend(children.get(p, []))
    return total


def run_process(bag: Path, out: Path, jobs: int | None = None) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "lidar_registration.cli", "process", str(bag), "--out",
           str(out), "--no-progress"] + ([] if jobs is None else ["--jobs", str(jobs)])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tree_peak = 0.0
    while proc.poll() is None:
        tree_peak = max(tree_peak, _tree_rss_mb(proc.pid))
        time.sleep(0.2)
    _, stderr = proc.communicate()
    proc.stderr = stderr
    wall = time.perf_counter() - t0
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    if proc.returncode != 0:
        raise RuntimeError(f"process failed: {proc.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    rep = summary["replay"]
    per_node = {}
    for name, node in summary["nodes"].items():
        per_node[name] = {topic: {"mean_ms": t["mean_ms"], "p95_ms": t["p95_ms"],
                                  "count": t["count"]}
                          for topic, t in node["timing"].items()}
        per_node[name]["finalize_s"] = node["finalize_s"]
    return {
        "bag_duration_s": rep["bag_duration_s"],
        "wall_s_including_startup": wall,
        "speed_x_realtime_including_startup": rep["bag_duration_s"] / wall,
        "replay_speed_x_realtime": rep["speed_x_realtime"],
        # the process tree's RSS, sampled every 0.2 s and summed over its processes
        "peak_rss_mb": tree_peak,
        # getrusage: the largest child this benchmark ever waited for (the simulator too)
        "peak_rss_largest_child_mb": max(peak_kb, before) / 1024.0,
        "processes": rep.get("processes", 1),
        "per_node": per_node,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--sensors", default="vlp16,hdl64")
    ap.add_argument("--jobs", type=int, default=None, help="process --jobs (default: its own)")
    args = ap.parse_args()
    results = {"duration_s": args.duration, "cpu": os.cpu_count(), "runs": {}}
    for sensor in args.sensors.split(","):
        bag = make_drive(sensor, args.duration)
        out = CACHE / f"run_{bag.name}"
        results["runs"][sensor] = run_process(bag, out, args.jobs)
        r = results["runs"][sensor]
        print(f"{sensor}: {r['bag_duration_s']:.1f} s drive in {r['wall_s_including_startup']:.1f}"
              f" s wall = {r['speed_x_realtime_including_startup']:.2f}x real time "
              f"(replay only {r['replay_speed_x_realtime']:.2f}x), {r['processes']} "
              f"process(es), peak RSS {r['peak_rss_mb']:.0f} MB (all processes)")
        for name, topics in r["per_node"].items():
            for topic, t in topics.items():
                if isinstance(t, dict):
                    print(f"    {name:<20} {topic:<26} {t['mean_ms']:8.2f} ms mean "
                          f"{t['p95_ms']:8.2f} ms p95  (n={t['count']})")
    dest = REPO / "bench" / "results" / "process.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():  # keep the other sensors' figures from earlier runs
        try:
            old = json.loads(dest.read_text())
            results["runs"] = {**old.get("runs", {}), **results["runs"]}
        except ValueError:
            pass
    dest.write_text(json.dumps(results, indent=2))
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
