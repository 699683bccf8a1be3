"""``lidar-registration process BAG``: the main offline job."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="MCAP file, rosbag2 folder or ROS 1 .bag")
    parser.add_argument("--out", default=None,
                        help="output directory (default: runs/<bag name>)")
    parser.add_argument("--params-file", default=None,
                        help="ROS 2 parameter YAML (node sections, /** for all); "
                             "default: config/params.yaml of the package when present")
    parser.add_argument("--topics", nargs="*", default=[], metavar="INPUT=BAG_TOPIC",
                        help="explicit input topics, e.g. points=/velodyne_points "
                             "imu/data=/imu (default: discovered by message type)")
    parser.add_argument("--calibration", default=None,
                        help="calibration YAML (lever arm, boresight, clock offset) for the "
                             "georeference node")
    parser.add_argument("--nodes", default=None,
                        help="comma-separated subset of nodes to run (default: all)")
    parser.add_argument("-p", "--param", action="append", default=[],
                        metavar="NODE.NAME=VALUE", help="override one parameter")
    parser.add_argument("--record-all", action="store_true",
                        help="record every message of every topic (default: the bulky "
                             "points/deskewed, points/fused and points/ground are recorded 1 "
                             "in 10)")
    parser.add_argument("--compression", choices=("none", "lz4", "zstd"), default="none",
                        help="chunk compression of output.mcap (none, as ros2 bag record's "
                             "default: point clouds compress poorly, lz4 gives ~75 %% of "
                             "the size for ~2-4 s of CPU per GB; zstd smaller, slower)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="processes (default: up to 2 as CPUs allow): the graph's "
                             "independent parts run side by side, same outputs")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--no-report", action="store_true")


def default_params_file() -> Path | None:
    here = Path(__file__).resolve().parents[2] / "config" / "params.yaml"
    return here if here.exists() else None


def run(args: argparse.Namespace) -> int:
    import yaml

    from lidar_registration.offline import keep_freed_memory, process_bag
    from lidar_registration.params import ParameterError

    keep_freed_memory()  # a batch job: freed clouds are reused, not unmapped

    bag = Path(args.bag)
    out = Path(args.out) if args.out else Path("runs") / bag.stem
    topics = {}
    for item in args.topics:
        key, sep, value = item.partition("=")
        if not sep:
            print(f"--topics: expected INPUT=BAG_TOPIC, got {item!r}", file=sys.stderr)
            return 2
        topics[key] = value
    overrides: dict[str, dict] = {}
    for item in args.param:
        key, sep, value = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or not dot:
            print(f"--param: expected NODE.NAME=VALUE, got {item!r}", file=sys.stderr)
            return 2
        overrides.setdefault(node, {})[name] = yaml.safe_load(value)
    calibration = None
    if args.calibration:
        calibration = yaml.safe_load(Path(args.calibration).read_text()) or {}
        if "calibration" in calibration and isinstance(calibration["calibration"], dict):
            calibration = calibration["calibration"]
    params_file = args.params_file or default_params_file()
    if args.params_file is None:
        # the shipped params.yaml holds the live defaults; offline ones win over it
        from lidar_registration.offline import PROCESS_DEFAULTS

        for node, values in PROCESS_DEFAULTS.items():
            for key, value in values.items():
                overrides.setdefault(node, {}).setdefault(key, value)
    try:
        summary = process_bag(bag, out, params_file=params_file, topics=topics,
                              nodes=args.nodes.split(",") if args.nodes else None,
                              overrides=overrides, progress=not args.no_progress,
                              report=not args.no_report, calibration=calibration,
                              record_all=args.record_all, compression=args.compression,
                              jobs=args.jobs)
    except (ValueError, FileNotFoundError, ParameterError) as exc:
        print(f"lidar-registration process: {exc}", file=sys.stderr)
        return 2
    rep = summary["replay"]
    print(f"processed {bag} -> {out}")
    print(f"  bag {rep['bag_duration_s']:.1f} s in {rep['total_wall_s']:.1f} s wall "
          f"({rep['speed_x_realtime'] or 0:.1f}x real time in replay)")
    for name, node in summary["nodes"].items():
        counts = ", ".join(f"{t}: {c['used']} used / {c['rejected']} rejected"
                           for t, c in node["inputs"].items())
        print(f"  {name}: {counts}")
    if summary["skipped"]["missing_inputs"]:
        print(f"  missing inputs: {', '.join(summary['skipped']['missing_inputs'])}")
    if summary["skipped"]["nodes"]:
        print(f"  skipped nodes: {json.dumps(summary['skipped']['nodes'])}")
    files = sorted(p.name for p in out.iterdir())
    print(f"  outputs: {', '.join(files)}")
    return 0
