"""``lidar-registration node NAME [node args]``: run one node as its own process.

``NAME`` is a node of the suite (``georeference``, ``motion_correction``, ``temporal_fusion``,
``obstacle_detection``, ``map_building``: the module ``lidar_registration.nodes.NAME``, the
same entry point as ``ros2 run lidar_registration NAME``) or ``package.module:Class`` for
any :class:`lidar_registration.runtime.Node` subclass. The node arguments are those of a ROS
node: ``--params-file F``, ``--output-dir D``, ``--backend dds|rclpy|replay``,
``--ros-args -p name:=value -r from:=to -r __ns:=/ns``. The backend defaults to ``dds``
(Cyclone DDS on the ROS 2 wire; ``config/cyclonedds.xml``: loopback only).
"""

from __future__ import annotations

import argparse
import importlib

NODE_NAMES = ("georeference", "motion_correction", "temporal_fusion", "obstacle_detection",
              "map_building")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help="node name (" + ", ".join(NODE_NAMES)
                        + ") or package.module:Class")
    parser.add_argument("node_args", nargs=argparse.REMAINDER,
                        help="--params-file F, --output-dir D, --backend B, --ros-args ...")


def resolve_node(name: str) -> tuple[object | None, type | None]:
    """``(module_with_main, None)`` for a suite node, ``(None, NodeClass)`` for
    ``module:Class``."""
    if ":" in name:
        mod_name, _, cls_name = name.partition(":")
        module = importlib.import_module(mod_name)
        return None, getattr(module, cls_name)
    module = importlib.import_module(f"lidar_registration.nodes.{name}")
    return module, None


def node_argv(node_args: list[str]) -> list[str]:
    """The node's argv with the dds backend unless one was asked for."""
    argv = list(node_args)
    if argv and argv[0] == "--":
        argv = argv[1:]
    head = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "--backend" not in head:
        argv = ["--backend", "dds"] + argv
    return argv


def run(args: argparse.Namespace) -> int:
    import logging

    log = logging.getLogger("lidar_registration.commands.node")
    try:
        module, cls = resolve_node(args.name)
    except (ImportError, AttributeError) as exc:
        log.error("unknown node '%s': %s", args.name, exc)
        return 2
    argv = node_argv(args.node_args)
    for handler in list(logging.root.handlers):  # let the node configure its own logging
        logging.root.removeHandler(handler)
    if module is not None:
        return int(module.main(argv) or 0)
    from lidar_registration.runtime import run_node

    return int(run_node(cls, argv) or 0)
