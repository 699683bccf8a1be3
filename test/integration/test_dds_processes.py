"""Node processes over DDS: ``lidar-registration launch`` starts nodes as separate processes;
killing one leaves the others running and communicating; SIGTERM to the launcher shuts the
rest down cleanly."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("cyclonedds")

from dds_support import (  # noqa: E402
    CLOUD_TYPE,
    REPO_DIR,
    env_for,
    fresh_domain,
    make_cloud,
)

from lidar_registration.runtime import QoS  # noqa: E402
from lidar_registration.runtime.dds import DdsContext  # noqa: E402


class _Lines:
    """Lines of a process's output, read on a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.q: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        threading.Thread(target=self._pump, args=(proc,), daemon=True).start()

    def _pump(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.q.put(line)

    def wait_for(self, pattern: str, timeout: float) -> re.Match | None:
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        for line in self.all:
            m = rx.search(line)
            if m:
                return m
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.1)
            except queue.Empty:
                continue
            self.all.append(line)
            m = rx.search(line)
            if m:
                return m
        return None

    def count(self, pattern: str) -> int:
        while not self.q.empty():
            self.all.append(self.q.get())
        return sum(1 for ln in self.all if re.search(pattern, ln))


def test_kill_one_node_process_others_keep_running():
    domain = fresh_domain()
    launch = subprocess.Popen(
        [sys.executable, "-m", "lidar_registration.cli", "launch", "--nodes",
         "dds_support:Relay,dds_support:Counter", "--remap", "in:=/proc_test/in",
         "--remap", "out:=/proc_test/out", "--shutdown-timeout", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env_for(domain),
        cwd=str(REPO_DIR))
    lines = _Lines(launch)
    ctx = DdsContext(domain_id=domain)
    try:
        relay_pid = int(lines.wait_for(r"started Relay \(pid (\d+)\)", 30).group(1))
        assert lines.wait_for(r"started Counter \(pid (\d+)\)", 5)
        out_msgs: list = []
        ctx.create_subscription(None, CLOUD_TYPE, "/proc_test/out", out_msgs.append,
                                QoS.default())
        pub = ctx.create_publisher(None, CLOUD_TYPE, "/proc_test/in", QoS.default())
        assert ctx.spin_until(lambda: pub.matched_count() >= 2, 30), "nodes did not match"
        assert ctx.spin_until(lambda: "/relay" in ctx.discovered_nodes()
                              and "/counter" in ctx.discovered_nodes(), 10)
        pub.publish(make_cloud(0, 5000))
        assert ctx.spin_until(lambda: len(out_msgs) >= 1, 15), "relay did not answer"
        assert lines.wait_for(r"\[Counter\] .*\"event\": \"count\"", 10)

        # kill -9 one node process: the other and the launcher keep running
        import os

        os.kill(relay_pid, signal.SIGKILL)
        assert lines.wait_for(r"Relay exited with code -9", 10)
        assert launch.poll() is None
        counted = lines.count(r"\[Counter\] .*\"event\": \"count\"")
        pub.publish(make_cloud(1, 5000))
        assert ctx.spin_until(
            lambda: lines.count(r"\[Counter\] .*\"event\": \"count\"") > counted, 15), \
            "counter stopped receiving after the relay died"
        assert len(out_msgs) == 1  # the dead relay published nothing more
        assert launch.poll() is None

        # SIGTERM the launcher: clean shutdown of the remaining node
        launch.send_signal(signal.SIGTERM)
        launch.wait(timeout=30)
        assert lines.wait_for(r"Counter: exit code 0", 5), "".join(lines.all[-20:])
        assert launch.returncode == 1  # one node died with -9
    finally:
        if launch.poll() is None:
            launch.kill()
            launch.wait()
        ctx.shutdown()


def test_node_command_rejects_unknown_node():
    proc = subprocess.run([sys.executable, "-m", "lidar_registration.cli", "node",
                           "no_such_node"], capture_output=True, text=True, timeout=60,
                          env=env_for(fresh_domain()), cwd=str(REPO_DIR))
    assert proc.returncode == 2
    assert "unknown node 'no_such_node'" in proc.stderr + proc.stdout



def test_launch_file_and_launch_command_start_the_same_graph():
    """launch/mapping.launch.py (ROS 2) and `lidar-registration launch` name the same five
    executables, and each is an installed entry point of setup.py."""
    import ast

    from lidar_registration.commands.node import NODE_NAMES

    tree = ast.parse((REPO_DIR / "launch" / "mapping.launch.py").read_text())
    nodes = next(n for n in tree.body if isinstance(n, ast.Assign)
                 and getattr(n.targets[0], "id", "") == "NODES")
    launch_nodes = [k.value for k in nodes.value.keys]
    assert launch_nodes == list(NODE_NAMES)
    setup = ast.parse((REPO_DIR / "setup.py").read_text())
    entry = next(n for n in setup.body if isinstance(n, ast.Assign)
                 and getattr(n.targets[0], "id", "") == "NODES")
    assert sorted(k.value for k in entry.value.keys) == sorted(NODE_NAMES)
    declared = {c.args[0].value for c in ast.walk(tree) if isinstance(c, ast.Call)
                and getattr(c.func, "id", "") == "DeclareLaunchArgument"
                and c.args and isinstance(c.args[0], ast.Constant)}
    assert {"params_file", "use_sim_time"} <= declared
