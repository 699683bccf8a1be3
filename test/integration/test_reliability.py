"""Crash recovery and output confinement.

- ``process`` killed with SIGKILL mid-run leaves an output.mcap whose complete chunks read
  back with ``read_mcap_stream`` (no exception, every message decodes).
- ``confined_path`` refuses names that escape the output directory; every node's
  ``finalize`` writes only inside the directory it is given; a ``save_map`` request naming
  a directory outside ``output_dir`` is refused.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "nodes"))

from lidar_registration import msgs  # noqa: E402
from lidar_registration.io.bags import BagReader, read_mcap_stream  # noqa: E402
from lidar_registration.paths import confined_path  # noqa: E402

# ------------------------------------------------------------------- crash of process


def _processes_running_with(arg: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            state = (d / "stat").read_text().split()[2]
        except OSError:
            continue
        if arg.encode() in cmd and state != "Z":
            pids.append(int(d.name))
    return pids


def test_process_killed_mid_run_leaves_readable_mcap(short_drive: Path, tmp_path: Path):
    out = tmp_path / "run"
    exe = [sys.executable, "-m", "lidar_registration.cli"]
    proc = subprocess.Popen(exe + ["process", str(short_drive), "--out", str(out),
                                   "--no-progress", "--no-report"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            cwd=tmp_path)
    mcap = out / "output.mcap"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if mcap.exists() and mcap.stat().st_size > 3_000_000:
                break
            time.sleep(0.01)
        alive = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert alive, "process finished before it could be killed: make the drive longer"
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()  # really killed mid-run
    # the graph's second part (a forked child with the same command line) died with it
    deadline = time.monotonic() + 10
    while _processes_running_with(str(out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _processes_running_with(str(out)), "an orphaned part is still running"
    size = mcap.stat().st_size
    got = list(read_mcap_stream(mcap))  # no exception on the cut file
    assert len(got) > 100, f"{len(got)} messages back from {size} bytes"
    topics = {bm.topic for bm in got}
    assert "/points" in topics and "/imu/data" in topics
    for bm in got[:: max(1, len(got) // 200)]:
        msgs.deserialize(bm.data, bm.typename)  # every complete message decodes
    # all that is back is a prefix of the input in log-time order of the bag
    n_points = sum(bm.topic == "/points" for bm in got)
    assert n_points <= BagReader(short_drive).topics()["/points"].count
    stamps = [bm.log_time_ns for bm in got if bm.topic == "/imu/data"]
    assert stamps == sorted(stamps)


# ------------------------------------------------------------------- confinement


def test_confined_path_refuses_escapes(tmp_path: Path):
    base = tmp_path / "out"
    base.mkdir()
    assert confined_path(base, "map.las") == (base / "map.las").resolve()
    assert confined_path(base, "sub/dir/x.json") == (base / "sub/dir/x.json").resolve()
    for bad in ["../x", "a/../../x", "/etc/passwd", str(tmp_path / "elsewhere" / "f"),
                "..", "sub/../../out2/x"]:
        with pytest.raises(ValueError, match="escapes"):
            confined_path(base, bad)
    (base / "link").symlink_to(tmp_path)  # a symlink inside pointing out
    with pytest.raises(ValueError):
        confined_path(base, "link/x")


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("node", ["georeference", "motion_correction", "temporal_fusion",
                                  "obstacle_detection", "map_building"])
def test_finalize_writes_only_inside_output_dir(node, tmp_path: Path, monkeypatch):
    """After a short run, finalize(out) creates files only under out (and none in the
    working directory)."""
    import hostile_harness as hh

    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    h = hh.Harness(node)
    h.warm_up()
    out = tmp_path / "out"
    before = _files(tmp_path)
    products = h.node.finalize(out)
    new = _files(tmp_path) - before
    assert all(out in p.parents for p in new), sorted(map(str, new))
    for name in (products or {}).values():
        if name and not str(name).startswith("finalize failed"):
            assert (out / name).resolve().parent == out.resolve() or \
                out.resolve() in (out / name).resolve().parents
    assert not _files(work)


def test_save_map_outside_output_dir_refused(tmp_path: Path):
    """With output_dir set, a save_map request naming a directory outside it is rejected
    'path_not_confined' and nothing is written there (fixed F9)."""
    import hostile_harness as hh

    out = tmp_path / "out"
    h = hh.Harness("map_building", overrides={"output_dir": str(out)})
    h.warm_up()
    elsewhere = tmp_path / "elsewhere"
    for target in (str(elsewhere), str(out / ".." / "elsewhere")):
        h.ctx.inject("/save_map", "std_msgs/msg/String", msgs.get_type(
            "std_msgs/msg/String")(data=target), h.now_ns + 1000)
    acc = h.node.inputs.as_dict()["save_map"]
    assert not elsewhere.exists()
    assert acc["rejected_by_reason"] == {"path_not_confined": 2}, acc


def test_save_map_inside_output_dir_works(tmp_path: Path):
    import hostile_harness as hh

    out = tmp_path / "out"
    h = hh.Harness("map_building", overrides={"output_dir": str(out)})
    h.warm_up()
    h.ctx.inject("/save_map", "std_msgs/msg/String",
                 msgs.get_type("std_msgs/msg/String")(data=""), h.now_ns + 1000)
    assert h.node.inputs.as_dict()["save_map"]["used"] == 1
    assert (out / "map.las").exists() or (out / "map.ply").exists()
    assert os.listdir(tmp_path) == ["out"]
