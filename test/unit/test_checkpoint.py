"""Atomic checkpoints: round trip, corrupt/missing files, and a real ``kill -9`` loop."""

from __future__ import annotations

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


def _state(i: int) -> dict:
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
sys.path.insert(0, {test_dir!r})
from test_checkpoint import _state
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
    script.write_text(_WRITER.format(test_dir=str(Path(__file__).parent)))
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
