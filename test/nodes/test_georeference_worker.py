"""Offline finalize: the forked georeferencing worker gives the same bytes as the work in
this process, and a failed worker falls back to it (logged)."""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_georeference_node as tg  # noqa: E402

from lidar_registration import msgs  # noqa: E402
from lidar_registration.msgs import pointcloud2 as pc2  # noqa: E402
from lidar_registration.nodes import georeference as geo  # noqa: E402


def _finalized(tmp_path: Path, name: str, **params) -> tuple:
    node, ctx, out, odo, expected = tg._run(params={"offline_smoothing": True, **params},
                                            tf=False, drive=tg._Drive(duration=8.0))
    node.finalize(tmp_path / name)
    assert node.inputs.balanced() and len(out) == len(expected) >= 6
    return ([msgs.serialize(c) for c in out], [msgs.serialize(o) for o in odo],
            (tmp_path / name / "trajectory.tum").read_bytes(), node)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    return _finalized(tmp_path_factory.mktemp("ref"), "ref", finalize_worker=False)


@pytest.mark.parametrize("params", [{}, {"spool_memory_mb": 0.0}])
def test_worker_gives_the_same_bytes(tmp_path, in_process, params, monkeypatch):
    forks = []
    real_fork = os.fork

    def counting_fork():
        forks.append(1)
        return real_fork()

    monkeypatch.setattr(geo.os, "fork", counting_fork)
    clouds, odo, tum, node = _finalized(tmp_path, "w", finalize_worker=True, **params)
    assert forks, "the worker was not used"
    assert clouds == in_process[0]
    assert odo == in_process[1]
    assert tum == in_process[2]


def test_utm_worker_gives_the_same_bytes(tmp_path):
    runs = [_finalized(tmp_path, f"u{w}", finalize_worker=w, map_projection="utm")
            for w in (False, True)]
    assert runs[0][:3] == runs[1][:3]
    arr = pc2.read_points(msgs.deserialize(runs[1][0][-1], "sensor_msgs/msg/PointCloud2"))
    assert 600_000 < float(np.nanmean(arr["x"])) < 800_000


def _slow_subscriber(monkeypatch, delay_s=0.03):
    real = geo.GeoreferenceNode._publish_cloud

    def slow(self, stamp_ns, out):
        time.sleep(delay_s)
        real(self, stamp_ns, out)

    monkeypatch.setattr(geo.GeoreferenceNode, "_publish_cloud", slow)


def test_worker_ahead_of_a_slow_subscriber_gives_the_same_bytes(tmp_path, in_process,
                                                                monkeypatch, caplog):
    _slow_subscriber(monkeypatch)
    with caplog.at_level(logging.INFO, logger=geo.log.name):
        clouds, odo, tum, _ = _finalized(tmp_path, "s", finalize_worker=True)
    used = [r.getMessage() for r in caplog.records if "by the finalize worker" in r.getMessage()]
    assert used and not used[0].startswith("georeference: 0 of"), used
    assert clouds == in_process[0] and odo == in_process[1] and tum == in_process[2]


def test_failed_worker_falls_back_here(tmp_path, in_process, monkeypatch, caplog):
    parent = os.getpid()
    real = geo._cloud_points
    calls = []

    def failing_in_the_worker(*args, **kwargs):
        if os.getpid() != parent and len(calls) >= 2:
            raise RuntimeError("worker failure (test)")
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(geo, "_cloud_points", failing_in_the_worker)
    _slow_subscriber(monkeypatch)  # the worker runs ahead, as beside map_building
    with caplog.at_level(logging.ERROR):
        clouds, odo, tum, _ = _finalized(tmp_path, "f", finalize_worker=True)
    assert any("finalize worker failed" in r.getMessage() and "worker failure (test)"
               in r.getMessage() for r in caplog.records)
    assert clouds == in_process[0] and odo == in_process[1] and tum == in_process[2]


def test_dead_worker_falls_back_here(tmp_path, in_process, monkeypatch, caplog):
    real_start = geo._AheadWorker.start

    def start_then_kill(*args, **kwargs):
        worker = real_start(*args, **kwargs)
        os.kill(worker.pid, 9)
        return worker

    monkeypatch.setattr(geo._AheadWorker, "start", start_then_kill)
    with caplog.at_level(logging.ERROR):
        clouds, odo, tum, _ = _finalized(tmp_path, "d", finalize_worker=True)
    assert any("finalize worker failed" in r.getMessage() for r in caplog.records)
    assert clouds == in_process[0] and odo == in_process[1] and tum == in_process[2]


def _ring_jobs():
    jobs = {k: (k, 1000) for k in range(0, 40, 3)}  # 504 + 240 bytes: a 1024-byte slot

    def compute(job):
        k = job[0]
        rec = np.zeros(50, [("a", "<f8"), ("b", "<u2")])
        rec["a"] = np.arange(50) * k
        return [rec, np.full((10, 3), float(k))]

    return jobs, compute


def test_ahead_worker_ring_smaller_than_the_jobs(monkeypatch):
    """More jobs than slots: the worker waits for slots given back, results in order."""
    monkeypatch.setattr(geo._AheadWorker, "RING_BYTES", 3 * 1024)
    jobs, compute = _ring_jobs()
    w = geo._AheadWorker.start(jobs, compute, {k: -k for k in jobs})
    assert w is not None and w.slots == 3
    try:
        for k in sorted(jobs):
            for _ in range(200):  # the caller slower than the worker: it is always ready
                if w.conn.poll(0.01):
                    break
            tag, (rec, arr) = w.take(k)
            assert tag == -k
            assert np.array_equal(rec["a"], np.arange(50) * k) and np.all(arr == k)
    finally:
        w.close()
    assert not w.failed and w.used == len(jobs)


def test_ahead_worker_shares_with_a_faster_caller(monkeypatch):
    """A caller faster than the worker waits at most for the job the worker is on and
    computes the ones it has not started (the worker skips them); results right, the
    worker ends normally."""
    monkeypatch.setattr(geo._AheadWorker, "RING_BYTES", 3 * 1024)
    jobs, compute = _ring_jobs()

    def slow(job):
        time.sleep(0.02)
        return compute(job)

    w = geo._AheadWorker.start(jobs, slow, {k: -k for k in jobs})
    got, waits = {}, []
    try:
        for k in sorted(jobs):
            t0 = time.perf_counter()
            r = w.take(k)
            waits.append(time.perf_counter() - t0)
            if r is None:
                got[k] = compute(jobs[k])
                time.sleep(0.02)  # the caller's own work on it
            else:
                got[k] = r[1]
    finally:
        w.close()
    assert not w.failed and w.used >= 1
    assert max(waits) < 0.15  # one job at most (20 ms), with room for a loaded host
    for k, (rec, arr) in got.items():
        assert np.array_equal(rec["a"], np.arange(50) * k) and np.all(arr == k)


def test_fork_failure_falls_back_here(tmp_path, in_process, monkeypatch, caplog):
    def no_fork():
        raise OSError("fork refused (test)")

    monkeypatch.setattr(geo.os, "fork", no_fork)
    with caplog.at_level(logging.ERROR):
        clouds, odo, tum, _ = _finalized(tmp_path, "nf", finalize_worker=True)
    assert any("cannot start the finalize worker" in r.getMessage() for r in caplog.records)
    assert clouds == in_process[0] and odo == in_process[1] and tum == in_process[2]
