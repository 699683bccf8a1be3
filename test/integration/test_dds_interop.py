"""Interop with an independent ROS 2 implementation: the Rust program in ``interop/``
(``ros2-client`` over RustDDS, which shares no code with our Cyclone DDS backend).

Both directions with 130,000-point clouds, reliable QoS: the Rust peer publishes ``/interop/in``
(content the test rebuilds independently), our ``Relay`` node (its own process, DDS backend)
checks it, adds 1 m to x and publishes ``/interop/out``, which the Rust peer receives and
checksums. The Rust peer also reports the node names it learns from ``ros_discovery_info``.

RustDDS discovers by multicast, so everything runs inside a network namespace this test
creates (only its own ``lo``, multicast enabled there) and deletes afterwards.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from dds_support import REPO_DIR, env_for, fresh_domain, json_lines, node_cmd

INTEROP_DIR = REPO_DIR / "interop"
TARGET_DIR = Path(os.environ.get("LR_INTEROP_TARGET_DIR",
                                 Path.home() / ".cache" / "lidar_registration" /
                                 "interop-target"))
BINARY = TARGET_DIR / "release" / "lr-interop"
N_CLOUDS = 10

NETNS_CYCLONE_XML = """<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any">
  <General><Interfaces><NetworkInterface name="lo" multicast="true"/></Interfaces>
    <AllowMulticast>spdp</AllowMulticast></General>
  <Internal><SocketReceiveBufferSize min="4MB"/></Internal>
</Domain></CycloneDDS>
"""

pytestmark = [pytest.mark.slow, pytest.mark.netns]


def _run(cmd: list[str], timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def interop_binary() -> Path:
    cargo = shutil.which("cargo") or str(Path.home() / ".cargo" / "bin" / "cargo")
    if not Path(cargo).exists():
        pytest.skip("cargo (Rust toolchain) not installed: cannot build interop/")
    env = dict(os.environ, CARGO_TARGET_DIR=str(TARGET_DIR))
    proc = subprocess.run([cargo, "build", "--release", "--locked", "-j", "2"],
                          cwd=INTEROP_DIR, env=env, capture_output=True, text=True,
                          timeout=1500)
    if proc.returncode != 0:
        pytest.fail(f"building interop/ failed:\n{proc.stderr[-3000:]}")
    return BINARY


@pytest.fixture()
def netns():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 `ip` not available: cannot create a network namespace")
    name = f"lr-test-{os.getpid()}"
    _run(["ip", "netns", "del", name])
    made = _run(["ip", "netns", "add", name])
    if made.returncode != 0:
        pytest.skip(f"network namespaces unavailable here (`ip netns add` failed: "
                    f"{made.stderr.strip()})")
    try:
        for cmd in (["ip", "link", "set", "lo", "up"],
                    ["ip", "link", "set", "lo", "multicast", "on"],
                    ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
            r = _run(["ip", "netns", "exec", name, *cmd])
            assert r.returncode == 0, f"{cmd}: {r.stderr}"
        links = _run(["ip", "netns", "exec", name, "ip", "-o", "link"]).stdout
        assert [ln.split(":")[1].strip() for ln in links.splitlines()] == ["lo"], links
        yield name
    finally:
        _run(["ip", "netns", "del", name])
    assert name not in _run(["ip", "netns", "list"]).stdout


def test_rust_ros2_client_both_directions(interop_binary, netns, tmp_path):
    domain = fresh_domain()
    xml = tmp_path / "cyclonedds_netns.xml"
    xml.write_text(NETNS_CYCLONE_XML)
    env = env_for(domain, {"CYCLONEDDS_URI": f"file://{xml}"})
    in_ns = ["ip", "netns", "exec", netns]
    relay = subprocess.Popen(
        in_ns + node_cmd("dds_support:Relay", "-r", "in:=/interop/in", "-r",
                         "out:=/interop/out"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        cwd=str(REPO_DIR))
    try:
        rust = subprocess.run(
            in_ns + [str(interop_binary), "--domain", str(domain), "--pub", "/interop/in",
                     "--sub", "/interop/out", "--count", str(N_CLOUDS), "--points", "130000",
                     "--rate", "10", "--timeout", "60"],
            capture_output=True, text=True, timeout=120)
    finally:
        relay.send_signal(2)
        try:
            relay_out, _ = relay.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            relay.kill()
            relay_out, _ = relay.communicate()
    events = json_lines(rust.stdout)
    done = [e for e in events if e["event"] == "done"]
    assert done, f"rust peer did not finish:\n{rust.stdout[-2000:]}\n{rust.stderr[-2000:]}"
    tx = [e for e in events if e["event"] == "tx"]
    rx = [e for e in events if e["event"] == "rx"]
    relayed = [e for e in json_lines(relay_out) if e.get("event") == "relay"]
    diag = f"rust: {done[0]}\nrelay output tail:\n{relay_out[-2000:]}"

    # Rust -> Python: every cloud arrived, bit-identical to what the Rust side sent,
    # and equal to the content rebuilt independently in Python
    assert len(tx) == N_CLOUDS, diag
    assert [e["in_crc32"] for e in relayed] == [e["crc32"] for e in tx], diag
    assert all(e["matches_reference"] for e in relayed), diag
    # Python -> Rust: every relayed cloud arrived intact at the Rust subscriber
    assert len(rx) == N_CLOUDS, diag
    assert [e["crc32"] for e in rx] == [e["out_crc32"] for e in relayed], diag
    assert all(e["width"] == 130000 and e["bytes"] == 130000 * 22 for e in rx)
    # our node name reached the Rust graph through ros_discovery_info
    nodes = {e["fqn"] for e in events if e["event"] == "node"}
    assert "/relay" in nodes, nodes
    assert relay.returncode == 0, relay_out[-2000:]


if __name__ == "__main__":  # pragma: no cover - manual run
    sys.exit(pytest.main([__file__, "-q"]))
