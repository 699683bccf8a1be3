"""``lidar-registration config``: default parameters of every node as ROS 2 YAML."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=None, help="write to this file instead of stdout")
    parser.add_argument("--check", default=None, metavar="PARAMS_YAML",
                        help="validate a params file against every node's schema")


def default_configs() -> dict:
    """``{node_name: default config}`` of every available node (its ``CONFIG_CLASS``)."""
    from lidar_registration.nodes import NODE_MODULES, node_class

    configs = {}
    for name in NODE_MODULES:
        try:
            cls = node_class(name)
        except ImportError:
            continue
        configs[name] = cls.CONFIG_CLASS()
    return configs


def run(args: argparse.Namespace) -> int:
    from lidar_registration.params import (
        ParameterError,
        config_fields,
        config_from_dict,
        dump_yaml,
        load_params_sections,
    )

    configs = default_configs()
    if args.check:
        ok = True
        for name, cfg in configs.items():
            try:
                shared, own = load_params_sections(args.check, name)
                declared = {n for n, _, _ in config_fields(type(cfg))}
                values = {k: v for k, v in shared.items() if k in declared}
                values.update(own)
                config_from_dict(type(cfg), values)
                print(f"{name}: ok")
            except ParameterError as exc:
                ok = False
                print(f"{name}: {exc}", file=sys.stderr)
        return 0 if ok else 1
    text = ("# Default parameters of every lidar_registration node "
            "(generated: lidar-registration config)\n" + dump_yaml(configs))
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0
