"""``lidar-registration launch``: the node graph of ``launch/mapping.launch.py`` as processes.

Starts one process per node (``lidar-registration node NAME``, DDS backend), prefixes their
output with ``[NAME]``, keeps the others running when one exits (as ``ros2 launch`` does for
non-required nodes), and on Ctrl-C / SIGTERM forwards SIGINT to every node, waits for them to
finalize and exit (``--shutdown-timeout``), then kills what is left.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from lidar_registration.commands.node import NODE_NAMES

log = logging.getLogger("lidar_registration.commands.launch")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params-file", default=None,
                        help="parameters of every node (default: config/params.yaml if present)")
    parser.add_argument("--use-sim-time", action="store_true",
                        help="nodes follow /clock (use with `play --clock`)")
    parser.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                        help="topic remapping applied to every node (repeatable)")
    parser.add_argument("--nodes", default=",".join(NODE_NAMES),
                        help="comma-separated nodes (names or module:Class) to start")
    parser.add_argument("--output-dir", default=None,
                        help="each node writes its products here at shutdown")
    parser.add_argument("--shutdown-timeout", type=float, default=15.0,
                        help="seconds to wait for the nodes after SIGINT before killing them")
    parser.add_argument("--log-level", default="info")


def _default_params() -> str | None:
    here = Path(__file__).resolve().parents[2] / "config" / "params.yaml"
    cwd = Path("config/params.yaml")
    for p in (cwd, here):
        if p.is_file():
            return str(p)
    return None


def node_command(name: str, params_file: str | None, use_sim_time: bool,
                 remaps: list[str], output_dir: str | None, log_level: str) -> list[str]:
    """The command line of one node process."""
    cmd = [sys.executable, "-m", "lidar_registration.cli", "node", name, "--backend", "dds",
           "--log-level", log_level]
    if params_file:
        cmd += ["--params-file", params_file]
    if output_dir:
        cmd += ["--output-dir", output_dir]
    ros = []
    if use_sim_time:
        ros += ["-p", "use_sim_time:=true"]
    for r in remaps:
        ros += ["-r", r]
    if ros:
        cmd += ["--ros-args"] + ros
    return cmd


def _pump(name: str, stream: object) -> None:
    for line in iter(stream.readline, b""):  # type: ignore[attr-defined]
        sys.stdout.write(f"[{name}] {line.decode(errors='replace')}")
        sys.stdout.flush()


class Launcher:
    """The running node processes."""

    def __init__(self, commands: dict[str, list[str]], env: dict[str, str] | None = None
                 ) -> None:
        self.commands = commands
        self.env = env
        self.procs: dict[str, subprocess.Popen] = {}
        self._stop = threading.Event()

    def start(self) -> None:
        for name, cmd in self.commands.items():
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=self.env,
                                    start_new_session=True)
            self.procs[name] = proc
            threading.Thread(target=_pump, args=(name, proc.stdout), daemon=True).start()
            print(f"[launch] started {name} (pid {proc.pid})", flush=True)

    def request_stop(self) -> None:
        self._stop.set()

    def wait(self) -> dict[str, int]:
        """Block until every node exited or a stop is requested; report exits as they
        happen."""
        reported: set[str] = set()
        while not self._stop.is_set():
            for name, proc in self.procs.items():
                rc = proc.poll()
                if rc is not None and name not in reported:
                    reported.add(name)
                    level = logging.INFO if rc == 0 else logging.ERROR
                    log.log(level, "node %s exited with code %s; the others keep running",
                            name, rc)
                    print(f"[launch] {name} exited with code {rc}", flush=True)
            if len(reported) == len(self.procs):
                break
            self._stop.wait(0.2)
        return {n: p.returncode for n, p in self.procs.items()}

    def shutdown(self, timeout_s: float) -> dict[str, int]:
        """SIGINT to every running node, wait ``timeout_s``, SIGKILL the rest."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for name, proc in self.procs.items():
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("node %s did not exit within %.0f s: killing it", name, timeout_s)
                proc.kill()
                proc.wait()
        return {n: p.returncode for n, p in self.procs.items()}


def run(args: argparse.Namespace) -> int:
    names = [n.strip() for n in args.nodes.split(",") if n.strip()]
    params = args.params_file or _default_params()
    commands = {}
    for n in names:
        label = n.rsplit(":", 1)[-1] if ":" in n else n
        commands[label] = node_command(n, params, args.use_sim_time, args.remap,
                                       args.output_dir, args.log_level)
    launcher = Launcher(commands, env=dict(os.environ))

    def _on_signal(signum: int, _frame: object) -> None:
        print(f"[launch] signal {signum}: shutting down", flush=True)
        launcher.request_stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    launcher.start()
    launcher.wait()
    codes = launcher.shutdown(args.shutdown_timeout)
    for name, rc in codes.items():
        print(f"[launch] {name}: exit code {rc}", flush=True)
    return 0 if all(rc in (0, -signal.SIGINT) for rc in codes.values()) else 1
