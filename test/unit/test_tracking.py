"""Constant-velocity Kalman tracking: velocity, ids, birth and death, gating."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_registration.tracking import Tracker, TrackingConfig

DT_NS = 100_000_000  # 10 Hz


def _run(tracker, positions_per_frame, t0=0):
    out = []
    for i, pos in enumerate(positions_per_frame):
        out.append(tracker.update(t0 + i * DT_NS, np.asarray(pos, float).reshape(-1, 2)))
    return out


def test_velocity_of_a_constant_velocity_object():
    rng = np.random.default_rng(0)
    v = np.array([8.0, -1.5])
    frames = [[np.array([5.0, 2.0]) + v * 0.1 * i + rng.normal(0, 0.1, 2)] for i in range(30)]
    tr = Tracker(TrackingConfig(measurement_noise_m=0.1, accel_noise_mps2=0.5))
    ids = _run(tr, frames)
    assert len({int(i[0]) for i in ids}) == 1          # one stable id
    (track,) = tr.confirmed_tracks()
    assert np.linalg.norm(track.velocity - v) < 0.3
    assert np.linalg.norm(track.position - (np.array([5.0, 2.0]) + v * 2.9)) < 0.3


def test_two_objects_keep_their_ids_in_any_detection_order():
    a0, va = np.array([0.0, 0.0]), np.array([10.0, 0.0])
    b0, vb = np.array([0.0, 3.5]), np.array([-2.0, 0.0])
    tr = Tracker()
    seen = {}
    for i in range(20):
        a, b = a0 + va * 0.1 * i, b0 + vb * 0.1 * i
        dets = np.array([a, b]) if i % 2 == 0 else np.array([b, a])
        ids = tr.update(i * DT_NS, dets)
        ia, ib = (ids[0], ids[1]) if i % 2 == 0 else (ids[1], ids[0])
        seen.setdefault("a", set()).add(int(ia))
        seen.setdefault("b", set()).add(int(ib))
    assert len(seen["a"]) == 1 and len(seen["b"]) == 1 and seen["a"] != seen["b"]
    vel = {t.id: t.velocity for t in tr.confirmed_tracks()}
    assert np.linalg.norm(vel[seen["a"].pop()] - va) < 0.5
    assert np.linalg.norm(vel[seen["b"].pop()] - vb) < 0.5


def test_birth_confirmation_and_death():
    cfg = TrackingConfig(min_hits=3, max_misses=2)
    tr = Tracker(cfg)
    _run(tr, [[[10.0, 0.0]]] * 2)
    assert tr.confirmed_tracks() == []                 # tentative until min_hits
    tr.update(2 * DT_NS, np.array([[10.0, 0.0]]))
    (t,) = tr.confirmed_tracks()
    tid = t.id
    # missed for max_misses frames: coasting, still there
    for i in range(3, 3 + cfg.max_misses):
        tr.update(i * DT_NS, np.zeros((0, 2)))
        assert [x.id for x in tr.tracks] == [tid]
    tr.update((3 + cfg.max_misses) * DT_NS, np.zeros((0, 2)))
    assert tr.tracks == [] and tid in tr.deleted_ids
    # a new object gets a new id (ids are never reused)
    new = tr.update((4 + cfg.max_misses) * DT_NS, np.array([[10.0, 0.0]]))
    assert int(new[0]) > tid


def test_tentative_track_dies_at_first_miss():
    tr = Tracker(TrackingConfig(min_hits=3))
    tr.update(0, np.array([[1.0, 1.0]]))
    tr.update(DT_NS, np.zeros((0, 2)))
    assert tr.tracks == []


def test_gating_far_detection_starts_a_new_track():
    tr = Tracker(TrackingConfig(gate_distance_m=3.0))
    _run(tr, [[[0.0, 0.0]]] * 5)
    ids = tr.update(5 * DT_NS, np.array([[0.0, 0.0], [20.0, 0.0]]))
    assert ids[0] != ids[1]
    old = {t.id for t in tr.tracks if t.hits >= 5}
    assert int(ids[0]) in old and int(ids[1]) not in old


def test_time_going_backwards_resets():
    tr = Tracker()
    _run(tr, [[[0.0, 0.0]]] * 4, t0=10 * DT_NS)
    tr.update(5 * DT_NS, np.array([[0.0, 0.0]]))
    assert tr.resets == 1 and len(tr.tracks) == 1 and not tr.tracks[0].confirmed


def test_empty_updates_are_fine():
    tr = Tracker()
    assert tr.update(0, np.zeros((0, 3))).shape == (0,)
    assert tr.update(DT_NS, []).shape == (0,)


@pytest.mark.parametrize("kw", [{"measurement_noise_m": 0.0}, {"min_hits": 0},
                                {"gate_chi2": -1.0}])
def test_config_rejects_bad_values(kw):
    with pytest.raises(ValueError):
        TrackingConfig(**kw)


def test_gate_uses_each_tracks_own_covariance():
    """The gate (all tracks at once) is the squared Mahalanobis distance with each track's
    own innovation covariance: a detection 2.5 m from a confirmed, settled track is out of
    its gate (a new track), the same offset from a new track (8 m/s velocity prior:
    wide covariance after one predict) is in it."""
    tr = Tracker(TrackingConfig(measurement_noise_m=0.1, accel_noise_mps2=0.5))
    for i in range(15):                              # settled, at rest, at (0, 0)
        tr.update(i * DT_NS, np.array([[0.0, 0.0], [20.0, 0.0]]) if i == 14
                  else np.array([[0.0, 0.0]]))
    settled, fresh = sorted(tr.tracks, key=lambda t: t.id)
    ids = tr.update(15 * DT_NS, np.array([[2.5, 0.0], [22.5, 0.0]]))
    assert ids[1] == fresh.id                       # in the wide gate of the new track
    assert ids[0] != settled.id                     # out of the settled track's gate
