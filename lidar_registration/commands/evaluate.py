"""``lidar-registration evaluate RUN_DIR --truth TRUTH_DIR``: metrics.json vs truth."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="output directory of `lidar-registration process`")
    parser.add_argument("--truth", default=None,
                        help="truth directory of the simulated drive (default: the bag's "
                             "truth/ folder, from the run's summary.json)")
    parser.add_argument("--only", default=None,
                        help="comma-separated metric groups (georef,deskew,obstacles,"
                             "mapping,planes)")


def run(args: argparse.Namespace) -> int:
    from lidar_registration.evaluation import METRIC_MODULES, evaluate_run

    run_dir = Path(args.run_dir)
    truth = Path(args.truth) if args.truth else None
    if truth is None:
        try:
            bag = Path(json.loads((run_dir / "summary.json").read_text())["bag"])
        except (OSError, KeyError, ValueError):
            print("evaluate: no --truth and no readable summary.json in the run", file=sys.stderr)
            return 2
        truth = (bag if bag.is_dir() else bag.parent) / "truth"
    if not truth.is_dir():
        print(f"evaluate: no truth directory at {truth}", file=sys.stderr)
        return 2
    modules = None
    if args.only:
        modules = [m for m in METRIC_MODULES if m.rsplit(".", 1)[-1] in args.only.split(",")]
    metrics, errors = evaluate_run(run_dir, truth, modules)
    out = {"run_dir": str(run_dir), "truth": str(truth), "metrics": metrics, "errors": errors}
    (run_dir / "metrics.json").write_text(json.dumps(out, indent=2, default=float))
    width = max([len(k) for k in metrics] + [6])
    for key in sorted(metrics):
        value = metrics[key]
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text}")
    for group, why in errors.items():
        print(f"[{group}] not computed: {why}", file=sys.stderr)
    print(f"wrote {run_dir / 'metrics.json'}")
    return 0
