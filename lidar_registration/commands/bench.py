"""``lidar-registration bench``: run the benchmarks in ``bench/`` and print one table.

Each ``bench/bench_*.py`` is run as its own process (``python -m bench.NAME``) from
the repository root and writes ``bench/results/<name>.json``; this command
collects them into ``bench/results/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*",
                        help="benchmarks to run (default: all bench/bench_*.py)")
    parser.add_argument("--list", action="store_true", help="list the benchmarks")
    parser.add_argument("--timeout", type=float, default=1800.0, help="per benchmark, s")


def _flatten(prefix: str, obj: object, out: dict) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out[prefix] = obj


def run(args: argparse.Namespace) -> int:
    bench_dir = REPO / "bench"
    if not bench_dir.is_dir():
        print("bench/ is not available (run from a source checkout)", file=sys.stderr)
        return 2
    available = sorted(p.stem for p in bench_dir.glob("bench_*.py"))
    if args.list:
        print("\n".join(available))
        return 0
    names = args.names or available
    results_dir = bench_dir / "results"
    results_dir.mkdir(exist_ok=True)
    status = {}
    for name in names:
        mod = name if name.startswith("bench_") else f"bench_{name}"
        if mod not in available:
            print(f"unknown benchmark {name!r}; available: {', '.join(available)}",
                  file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        print(f"== {mod}", flush=True)
        try:
            proc = subprocess.run([sys.executable, "-m", f"bench.{mod}"], cwd=REPO,
                                  timeout=args.timeout)
            status[mod] = {"returncode": proc.returncode,
                           "wall_s": round(time.perf_counter() - t0, 2)}
        except subprocess.TimeoutExpired:
            status[mod] = {"returncode": None, "wall_s": args.timeout, "error": "timeout"}
    table = {}
    for path in sorted(results_dir.glob("*.json")):
        if path.name == "summary.json":
            continue
        try:
            flat: dict = {}
            _flatten("", json.loads(path.read_text()), flat)
            table[path.stem] = flat
        except ValueError:
            continue
    (results_dir / "summary.json").write_text(json.dumps({"runs": status, "results": table},
                                                         indent=2))
    print("\nbenchmark                      figure                                   value")
    for bench, flat in table.items():
        for key, value in flat.items():
            print(f"{bench:<30} {key:<40} {value:.6g}")
    failed = [m for m, s in status.items() if s.get("returncode") != 0]
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0
