"""The ``lidar-registration`` command: one subcommand per module in ``commands/``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from lidar_registration import __version__

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("lidar_registration.commands.info",
             "list a bag's topics, types, counts, rates and time span"),
    "simulate": ("lidar_registration.commands.simulate",
                 "simulate a mobile-mapping drive with ground truth"),
    "process": ("lidar_registration.commands.process",
                "run the five nodes over a bag (replay) and write map, trajectory, report"),
    "evaluate": ("lidar_registration.commands.evaluate",
                 "compute metrics of a processed run against simulator truth"),
    "calibrate": ("lidar_registration.commands.calibrate",
                  "estimate lever arm, boresight and clock offset from control points"),
    "align": ("lidar_registration.commands.align",
              "align two maps/clouds by conjugate features (closed form), print q_a/q_r"),
    "node": ("lidar_registration.commands.node", "run one node as a process (DDS backend)"),
    "launch": ("lidar_registration.commands.launch",
               "start the node graph as processes (DDS backend)"),
    "play": ("lidar_registration.commands.play", "publish a bag over DDS like ros2 bag play"),
    "record": ("lidar_registration.commands.record", "record topics from DDS into MCAP"),
    "config": ("lidar_registration.commands.config",
               "print or write the default parameters of every node (YAML)"),
    "bench": ("lidar_registration.commands.bench", "run the benchmarks in bench/"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="lidar-registration",
        description="Mobile-mapping LiDAR node suite: offline processing, simulation, "
                    "evaluation and live operation.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers = {}
    for name, (_module, help_text) in COMMANDS.items():
        subparsers[name] = sub.add_parser(name, help=help_text, description=help_text)
    return parser, subparsers


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser, subparsers = build_parser()
    # add only the chosen command's arguments (its module may be heavy to import)
    name = next((a for a in argv if not a.startswith("-")), None)
    if name in COMMANDS:
        try:
            module = importlib.import_module(COMMANDS[name][0])
        except ModuleNotFoundError as exc:
            if exc.name == COMMANDS[name][0]:
                print(f"lidar-registration: command '{name}' is not available in this build",
                      file=sys.stderr)
                return 2
            raise
        module.add_arguments(subparsers[name])
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="[%(levelname)s] [%(name)s]: %(message)s")
    if args.command is None:
        parser.print_help()
        return 1
    return int(module.run(args) or 0)


#: batch commands whose process ends without Python's teardown (see :func:`entry`)
FAST_EXIT_COMMANDS = frozenset({"process", "evaluate", "simulate"})


def entry() -> None:
    """The console script: :func:`main`, then, after a batch command, the process ends
    at once (``os._exit``) instead of freeing a heap of ~1 GB object by object and
    unloading open3d (~1 s of a 30 s drive's ``process``); every output is written and
    closed by then, the logs and standard streams are flushed first. Under a profiler or
    a tracer (``python -m cProfile``, coverage) the process exits normally."""
    argv = sys.argv[1:]
    rc = main(argv)
    name = next((a for a in argv if not a.startswith("-")), None)
    # not under a profiler or tracer (cProfile, coverage): they write their data at exit
    if name in FAST_EXIT_COMMANDS and sys.getprofile() is None and sys.gettrace() is None:
        import os

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
