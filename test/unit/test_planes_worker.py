"""The planar map's EM in a worker process: the same planes as in this process, update for
update; a worker that dies or never starts loses nothing."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import planar_scenes as ps  # noqa: E402

from lidar_registration.planes import OnlinePlanarMap, PlanarMapConfig  # noqa: E402
from lidar_registration.planes_worker import PlanarMapWorker  # noqa: E402


@pytest.fixture(scope="module")
def keyframes():
    rng = np.random.default_rng(4)
    return list(ps.drive(ps.corridor(), [2, 0, 0], [40, 0, 0], 0.5, rng=rng))


def _same(a, b):
    assert a.steps == b.steps
    pa, pb = a.planes, b.planes
    assert [p.id for p in pa] == [p.id for p in pb]
    for x, y in zip(pa, pb):  # the same arithmetic (to rounding: numpy's SIMD reductions
        # may round differently with another memory alignment)
        np.testing.assert_allclose(x.normal, y.normal, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x.center, y.center, rtol=0, atol=1e-9)
        np.testing.assert_allclose(x.extent, y.extent, rtol=0, atol=1e-9)
        assert x.support == y.support


def test_worker_equals_the_map_in_this_process(keyframes):
    here, there = OnlinePlanarMap(PlanarMapConfig()), PlanarMapWorker(PlanarMapConfig())
    try:
        for i, (pts, origin) in enumerate(keyframes):
            assert here.update(pts, origin) == there.update(pts, origin)
            if i in (3, 20):  # reads in the middle wait for the worker, then go on
                _same(here, there)
        assert here.steps > 10 and len(here.planes) >= 4
        _same(here, there)
        ja, jb = here.to_json(), there.to_json()
        assert [p["id"] for p in ja["planes"]] == [p["id"] for p in jb["planes"]]
        assert {k: v for k, v in ja.items() if k != "planes"} \
            == {k: v for k, v in jb.items() if k != "planes"}
        assert there.error is None and not there.in_process
    finally:
        there.close()
    _same(here, there)  # readable after close (the worker's state was fetched)
    assert there.in_process


def test_worker_death_goes_on_here_without_loss(keyframes):
    here = OnlinePlanarMap(PlanarMapConfig())
    # a tiny history bound: snapshots are taken along the way, the fallback starts from one
    there = PlanarMapWorker(PlanarMapConfig(), history_max_bytes=100_000)
    half = len(keyframes) // 2
    for pts, origin in keyframes[:half]:
        here.update(pts, origin)
        there.update(pts, origin)
    assert there._snapshot is not None
    there._proc.kill()
    there._proc.wait()
    for pts, origin in keyframes[half:]:
        here.update(pts, origin)
        there.update(pts, origin)
    _same(here, there)
    assert there.in_process and "worker lost" in there.error
    there.close()


def test_worker_that_cannot_start(monkeypatch, keyframes):
    there = PlanarMapWorker(PlanarMapConfig())

    def no_start():
        raise OSError("no such interpreter")

    monkeypatch.setattr(there, "_start", no_start)
    here = OnlinePlanarMap(PlanarMapConfig())
    for pts, origin in keyframes[:12]:
        here.update(pts, origin)
        there.update(pts, origin)
    _same(here, there)
    assert there.in_process and "no such interpreter" in there.error


def test_never_fed_starts_no_process():
    there = PlanarMapWorker(PlanarMapConfig())
    assert there.update(np.full((5, 3), np.nan), np.zeros(3)) is False  # skipped here
    assert there.planes == [] and there.steps == 0 and there.to_json()["count"] == 0
    assert there._proc is None
    there.close()
    assert there._proc is None and there.error is None


def test_mapper_and_node_use_the_worker():
    from lidar_registration.mapping import MapBuildingConfig, Mapper

    cfg = MapBuildingConfig(planes_worker=True, planes=PlanarMapConfig(enabled=True))
    mapper = Mapper(cfg)
    assert isinstance(mapper.planar_map, PlanarMapWorker)
    assert mapper.planes_version == 0
    mapper.close()
