"""Atomic checkpoints: round trip, corrupt/missing files, and a real ``kill -9`` loop."""

from __future__ import annotations

import functools
import inspect
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lidar_registration.checkpoint import (
    MAGIC,
    load_checkpoint,
    save_checkpoint,
    stale_temp_files,
)


def _state(i):
    """The state of index i (its source is also run by the kill test's writer)."""
    n = 50_000 + (i * 7919) % 150_000
    return {"values": np.full(n, float(i)), "ids": np.arange(n % 97, dtype=np.int32),
            "voxels": np.full((3, 4), i, np.int64), "i": i, "n": n,
            "meta": {"frame": "map", "sigma": [0.1, 0.2]}}


def test_round_trip_exact(tmp_path):
    st = _state(3)
    st["empty"] = np.zeros((0, 3), np.float32)
    st["nan"] = float("nan")
    path = save_checkpoint(tmp_path / "map.ckpt", st)
    got = load_checkpoint(path)
    assert set(got) == set(st)
    for k, v in st.items():
        if isinstance(v, np.ndarray):
            assert got[k].dtype == v.dtype and got[k].shape == v.shape
            assert np.array_equal(got[k], v)
    assert got["i"] == 3 and got["meta"] == {"frame": "map", "sigma": [0.1, 0.2]}
    assert np.isnan(got["nan"])
    assert path.read_bytes().startswith(MAGIC)


def test_missing_file_returns_none(tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="lidar_registration.checkpoint"):
        assert load_checkpoint(tmp_path / "absent.ckpt") is None
    assert "no checkpoint" in caplog.text


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty", "bad_zip"])
def test_corrupt_file_returns_none_and_logs(tmp_path, caplog, damage):
    path = save_checkpoint(tmp_path / "c.ckpt", _state(1))
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":
        raw[-100] ^= 0xFF
    elif damage == "garbage":
        raw = bytearray(os.urandom(len(raw)))
    elif damage == "empty":
        raw = bytearray()
    else:  # valid header and checksum over a payload that is not an npz
        import hashlib
        import struct

        payload = b"not a zip archive at all" * 10
        raw = bytearray(MAGIC + struct.pack("<Q32s", len(payload),
                                            hashlib.sha256(payload).digest()) + payload)
    path.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="lidar_registration.checkpoint"):
        assert load_checkpoint(path) is None
    assert str(path) in caplog.text


def test_unstorable_state_refused_and_old_checkpoint_kept(tmp_path):
    path = save_checkpoint(tmp_path / "c.ckpt", _state(5))
    with pytest.raises(ValueError, match="object"):
        save_checkpoint(path, {"bad": np.array([object()], dtype=object)})
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(path, {"bad": {1, 2}})
    assert load_checkpoint(path)["i"] == 5
    assert stale_temp_files(path) == []


_WRITER = r"""
import sys, numpy as np
from lidar_registration.checkpoint import load_checkpoint, save_checkpoint
path = sys.argv[1]
old = load_checkpoint(path)
i = 0 if old is None else int(old["i"]) + 1      # resume after the last complete state
print(i, flush=True)
while True:
    save_checkpoint(path, _state(i))
    i += 1
"""


def test_kill_9_always_leaves_a_complete_checkpoint(tmp_path):
    """A writer saving ~1 MB checkpoints in a loop is SIGKILLed at random moments; the
    file on disk always loads, is one complete state (values consistent with its index),
    and a restarted writer resumes from it."""
    path = tmp_path / "map.ckpt"
    script = tmp_path / "writer.py"
    script.write_text("import numpy as np\n" + inspect.getsource(_state) + _WRITER)
    rng = np.random.default_rng(11)
    last_i = -1
    starts = []
    for _round in range(8):
        proc = subprocess.Popen([sys.executable, str(script), str(path)],
                                stdout=subprocess.PIPE, text=True)
        try:
            starts.append(int(proc.stdout.readline()))
            time.sleep(float(rng.uniform(0.02, 0.35)))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
            proc.stdout.close()
        assert proc.returncode == -signal.SIGKILL
        st = load_checkpoint(path)
        if st is None:  # killed before its first write: only possible with nothing on disk
            assert last_i == -1 and not path.exists()
            continue
        i = int(st["i"])
        exp = _state(i)
        assert st["n"] == exp["n"] and len(st["values"]) == exp["n"]
        assert np.all(st["values"] == float(i))
        assert np.array_equal(st["voxels"], exp["voxels"]) and st["meta"] == exp["meta"]
        assert i >= last_i
        last_i = i
    # every restart resumed after the state on disk (never from scratch once one existed)
    assert last_i > 0 and starts[-1] > 0 and starts == sorted(starts)
    # stale temporary files from killed writers do not pile up
    assert len(stale_temp_files(path)) <= 1


# ------------------------------------------------------------------ the map building state


@functools.cache
def _mapping_harness():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "nodes"))
    import hostile_harness as hh

    h = hh.Harness("map_building")
    h.warm_up()
    h.play_for(1.0)
    return hh, h


def test_mapper_state_round_trip_resumes_identically(tmp_path):
    """Save the mapper mid-run, restore into a fresh Mapper: same map, path, correction,
    records; the next scan registers on both to nearly the same pose (not bit-identical:
    the restored mapper rebuilds its registration target around the new scan)."""
    from lidar_registration.map_checkpoint import mapper_state, restore_mapper
    from lidar_registration.mapping import Mapper

    hh, h = _mapping_harness()
    m0 = h.node.mapper
    path = save_checkpoint(tmp_path / "map.ckpt", mapper_state(m0, h.now_ns))
    m1 = Mapper(h.node.config)
    n = restore_mapper(m1, load_checkpoint(path))
    assert n == m0.map.n_points > 1000
    a = np.asarray(sorted(map(tuple, m0.points())))
    b = np.asarray(sorted(map(tuple, m1.points())))
    assert np.array_equal(a, b)
    assert np.array_equal(m0.C, m1.C) and np.array_equal(m0.P, m1.P)
    assert [t for t, _ in m0.path] == [t for t, _ in m1.path]
    assert len(m1.records) == len(m0.records)
    # the next scan: same input to both mappers
    from lidar_registration.msgs import pointcloud2 as pc2

    _topic, _t, cloud = h.good_message("cloud", int((h.now_ns - hh.T0_NS) / 1e8) + 1)
    stamp = hh.msgs.stamp_to_ns(cloud.header.stamp)
    arr = pc2.read_points(cloud)
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(float)
    T = h._pose(stamp)
    cov = np.diag([0.02 ** 2] * 3 + [0.002 ** 2] * 3)
    r0 = m0.process(stamp, xyz, T, cov)
    r1 = m1.process(stamp, xyz, T, cov)
    assert r0.accepted and r1.accepted
    d = np.linalg.norm(r0.T_map_base[:3, 3] - r1.T_map_base[:3, 3])
    assert d < 0.3, d


def test_mapper_state_of_other_voxel_size_refused(tmp_path):
    from lidar_registration.map_checkpoint import mapper_state, restore_mapper
    from lidar_registration.mapping import MapBuildingConfig, Mapper
    from lidar_registration.voxel_map import VoxelMapConfig

    _hh, h = _mapping_harness()
    st = mapper_state(h.node.mapper)
    other = MapBuildingConfig(voxel_map=VoxelMapConfig(
        voxel_size_m=h.node.config.voxel_map.voxel_size_m * 2))
    with pytest.raises(ValueError, match="voxel size"):
        restore_mapper(Mapper(other), st)


_NODE_WRITER = r"""
import sys
sys.path.insert(0, {nodes_dir!r})
import hostile_harness as hh
h = hh.Harness("map_building", overrides={overrides!r})
h.warm_up()
while True:
    h.play_for(0.5)
    print(h.now_ns, h.node.mapper.map.n_points, flush=True)
"""


def test_map_building_node_resumes_after_kill_9(tmp_path):
    """A map_building node checkpointing every 0.5 s of data is SIGKILLed mid-run; a node
    restarted with the same parameters resumes from the checkpoint (map, scans) and keeps
    mapping."""
    import json as _json

    out = tmp_path / "out"
    over = {"output_dir": str(out), "checkpoint_path": "map.ckpt",
            "checkpoint_interval_s": 0.5}
    script = tmp_path / "node.py"
    script.write_text(_NODE_WRITER.format(
        nodes_dir=str(Path(__file__).resolve().parents[1] / "nodes"),
        overrides=_json.loads(_json.dumps(over))))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            stderr=subprocess.DEVNULL)
    try:
        lines = [proc.stdout.readline() for _ in range(4)]
        assert all(lines), lines
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
    state = load_checkpoint(out / "map.ckpt")
    assert state is not None and len(state["map_points"]) > 1000
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "nodes"))
    import hostile_harness as hh

    h = hh.Harness("map_building", overrides=over)
    node = h.node
    assert node.mapper.map.n_points == len(state["map_points"])
    assert len(node.mapper.records) == len(state["records"]) > 0
    node.update_diagnostics()
    assert node.diagnostics.values.get("checkpoint") == "resumed"
    n0 = node.mapper.map.n_points
    used0 = node.inputs.as_dict().get("points/georeferenced", {}).get("used", 0)
    h.warm_up()
    assert node.inputs.as_dict()["points/georeferenced"]["used"] > used0
    assert node.mapper.map.n_points >= n0


def test_map_building_checkpoint_path_escaping_output_dir_refused(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "nodes"))
    import hostile_harness as hh

    out = tmp_path / "out"
    h = hh.Harness("map_building", overrides={
        "output_dir": str(out), "checkpoint_path": "../escape.ckpt",
        "checkpoint_interval_s": 0.2})
    h.warm_up()
    h.node.update_diagnostics()
    assert h.node.diagnostics.values.get("checkpoint") == "refused"
    assert not (tmp_path / "escape.ckpt").exists()
