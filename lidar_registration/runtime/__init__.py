"""rclpy-shaped node runtime with three backends.

- ``replay``: in-process, driven by bag time (``runtime.replay.ReplayContext``);
  deterministic, as fast as the CPU allows; used by ``lidar-registration process``.
- ``dds``: Cyclone DDS speaking the ROS 2 wire protocol (``runtime.dds``).
- ``rclpy``: real rclpy on a robot (``runtime.rclpy_backend``).

``run_node`` picks rclpy when it is importable, else dds;
``LIDAR_REGISTRATION_BACKEND=replay|dds|rclpy`` (or ``--backend``) overrides.
Backends import their middleware lazily: importing this package needs neither.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any

from lidar_registration.runtime.context import Context, resolve_topic
from lidar_registration.runtime.node import ERROR, OK, STALE, WARN, Node, Parameter
from lidar_registration.runtime.qos import QoS, qos_compatible

__all__ = [
    "Node",
    "Parameter",
    "QoS",
    "qos_compatible",
    "Context",
    "resolve_topic",
    "OK",
    "WARN",
    "ERROR",
    "STALE",
    "select_backend",
    "create_context",
    "get_default_context",
    "set_default_context",
    "parse_node_args",
    "run_node",
]

_default_context: Context | None = None


def select_backend(requested: str | None = None) -> str:
    """Backend name: explicit request, else $LIDAR_REGISTRATION_BACKEND, else rclpy if
    importable, else dds."""
    name = requested or os.environ.get("LIDAR_REGISTRATION_BACKEND")
    if name:
        if name not in ("replay", "dds", "rclpy"):
            raise ValueError(f"unknown backend {name!r} (replay, dds, rclpy)")
        return name
    return "rclpy" if importlib.util.find_spec("rclpy") is not None else "dds"


def create_context(backend: str | None = None, **kwargs: Any) -> Context:
    name = select_backend(backend)
    if name == "replay":
        from lidar_registration.runtime.replay import ReplayContext

        return ReplayContext(**kwargs)
    if name == "dds":
        from lidar_registration.runtime import dds

        return dds.DdsContext(**kwargs)
    from lidar_registration.runtime import rclpy_backend

    return rclpy_backend.RclpyContext(**kwargs)


def get_default_context() -> Context:
    global _default_context
    if _default_context is None:
        _default_context = create_context()
    return _default_context


def set_default_context(ctx: Context | None) -> None:
    global _default_context
    _default_context = ctx


def _parse_value(text: str) -> Any:
    import yaml

    return yaml.safe_load(text)


def parse_node_args(argv: list[str] | None) -> argparse.Namespace:
    """Node command line: ``--params-file F``, ``--backend B``, ``--output-dir D`` and the ROS
    form ``--ros-args [-p name:=value] [-r from:=to] [--params-file F] [-r __ns:=/ns]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros: list[str] = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        ros = argv[i + 1:]
        argv = argv[:i]
        if "--" in ros:
            ros = ros[:ros.index("--")]
    parser = argparse.ArgumentParser(add_help=True)
    parser.add_argument("--params-file", action="append", default=[])
    parser.add_argument("--backend", default=None)
    parser.add_argument("--output-dir", default=None)
    parser.add_argument("--log-level", default="info")
    ns = parser.parse_args(argv)
    ns.overrides = {}
    ns.remappings = {}
    ns.namespace = "/"
    ns.node_name = None
    j = 0
    while j < len(ros):
        tok = ros[j]
        if tok in ("-p", "--param") and j + 1 < len(ros):
            key, _, val = ros[j + 1].partition(":=")
            ns.overrides[key] = _parse_value(val)
            j += 2
        elif tok in ("-r", "--remap") and j + 1 < len(ros):
            src, _, dst = ros[j + 1].partition(":=")
            if src == "__ns":
                ns.namespace = dst
            elif src == "__node":
                ns.node_name = dst
            else:
                ns.remappings[src] = dst
            j += 2
        elif tok == "--params-file" and j + 1 < len(ros):
            ns.params_file.append(ros[j + 1])
            j += 2
        else:
            j += 1
    return ns


def run_node(node_cls: type, argv: list[str] | None = None, node_name: str | None = None
             ) -> int:
    """Entry point of a node executable: parse args, pick a backend, spin until
    SIGINT/SIGTERM, finalize products, shut down cleanly."""
    from lidar_registration.params import ParameterError, load_params_sections

    args = parse_node_args(argv)
    level = getattr(logging, args.log_level.upper(), logging.INFO)
    logging.basicConfig(level=level, format="[%(levelname)s] [%(name)s]: %(message)s")
    logging.getLogger().setLevel(level)  # also when a caller (the CLI) configured logging
    name = args.node_name or node_name or getattr(node_cls, "NODE_NAME", node_cls.__name__)
    overrides: dict[str, Any] = {}
    shared: dict[str, Any] = {}
    try:
        for path in args.params_file:
            file_shared, own = load_params_sections(path, name)
            shared.update(file_shared)
            overrides.update(own)
    except (OSError, ParameterError) as exc:
        logging.getLogger("lidar_registration").error("cannot load parameters: %s", exc)
        return 2
    overrides.update(args.overrides)
    ctx = create_context(args.backend)
    set_default_context(ctx)
    try:
        node = node_cls(context=ctx, parameter_overrides=overrides, shared_overrides=shared,
                        remappings=args.remappings, namespace=args.namespace)
    except ParameterError as exc:
        logging.getLogger("lidar_registration").error("%s", exc)
        ctx.shutdown()
        return 2

    def _stop(signum: int, _frame: Any) -> None:
        ctx.request_shutdown() if hasattr(ctx, "request_shutdown") else ctx.shutdown()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        ctx.spin()
    except KeyboardInterrupt:
        pass
    finally:
        out = args.output_dir or (node.get_parameter("output_dir").value
                                  if node.has_parameter("output_dir") else None)
        if out:
            try:
                node.finalize(Path(out))
            except Exception as exc:  # noqa: BLE001 - report, still shut down
                node.get_logger().error(f"finalize failed: {exc}")
        node.destroy_node()
        ctx.shutdown()
    return 0
