"""``lidar-registration info BAG``: topics, types, counts, rates and time span."""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="MCAP file, rosbag2 folder (mcap/sqlite3) or ROS 1 .bag")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def bag_info(path: str) -> dict:
    """Summary of a bag as a dict."""
    from lidar_registration.io.bags import BagReader

    reader = BagReader(path)
    topics = reader.topics()
    span = reader.time_span_ns()
    return {
        "path": str(path),
        "storage": reader.kind,
        "start_ns": span[0] if span else None,
        "end_ns": span[1] if span else None,
        "duration_s": (span[1] - span[0]) * 1e-9 if span else 0.0,
        "message_count": sum(t.count for t in topics.values()),
        "topics": [{"name": t.name, "type": t.typename, "count": t.count,
                    "rate_hz": round(t.rate_hz, 3),
                    "first_ns": t.first_ns, "last_ns": t.last_ns}
                   for t in sorted(topics.values(), key=lambda t: t.name)],
    }


def run(args: argparse.Namespace) -> int:
    try:
        info = bag_info(args.bag)
    except Exception as exc:  # noqa: BLE001 - a missing or unreadable bag: say so, exit 2
        print(f"lidar-registration info: cannot read {args.bag}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info, indent=2))
        return 0

    def when(ns: int | None) -> str:
        if ns is None:
            return "-"
        return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).isoformat(
            timespec="milliseconds")

    print(f"Bag:       {info['path']} ({info['storage']})")
    print(f"Duration:  {info['duration_s']:.3f} s")
    print(f"Start:     {when(info['start_ns'])}")
    print(f"End:       {when(info['end_ns'])}")
    print(f"Messages:  {info['message_count']}")
    width = max([len(t["name"]) for t in info["topics"]] + [5])
    twidth = max([len(t["type"]) for t in info["topics"]] + [4])
    print(f"{'topic':<{width}}  {'type':<{twidth}}  {'count':>7}  {'rate_hz':>8}")
    for t in info["topics"]:
        print(f"{t['name']:<{width}}  {t['type']:<{twidth}}  {t['count']:>7}  "
              f"{t['rate_hz']:>8.2f}")
    return 0
