"""The filter keeps its smoothing store without copies (docs/GEOREFERENCE.md, Speed): the
same numbers, bit for bit, as a filter that copies every stored array (as it used to),
through the paths that change state: steps, updates (fix, velocity, odometry), late
fixes, a gate reset (which changes P in place) and the GNSS error states."""

from __future__ import annotations

import gnss_synth as gs
import numpy as np
import pytest

from lidar_registration.gnss_ins import FusionConfig, GnssInsFusion

LEVER = (-0.3, 0.1, 1.2)
_KEYS = ("p", "v", "R", "ba", "bg", "P", "gbv")


class _Copying(GnssInsFusion):
    """The reference: every array of the store copied when it is stored."""

    def _copy_last(self) -> None:
        if self._store is not None:
            for k in _KEYS:
                self._store[k][-1] = np.array(self._store[k][-1], copy=True)

    def _record(self, first: bool = False, Fb=None) -> None:
        super()._record(first, Fb)
        self._copy_last()

    def _inject(self, dx: np.ndarray) -> None:
        super()._inject(dx)
        self._copy_last()


def _feed(f: GnssInsFusion, sy: gs.Synth) -> list:
    """The drive in time order: fixes 20..25 shifted by 25 m (five gated in a row: a gate
    reset), every 7th fix delivered late (after the next IMU samples), odometry."""
    events = [(int(t), 0, i) for i, t in enumerate(sy.imu_t_ns)]
    for i, t in enumerate(sy.fix_t_ns):
        events.append((int(t) + (30_000_000 if i % 7 == 3 else 0), 1, i))
    events += [(int(t), 2, i) for i, t in enumerate(sy.odom_t_ns)]
    events.sort()
    out = []
    cov = np.eye(3) * sy.fix_sigma ** 2
    for _, kind, i in events:
        if kind == 0:
            r = f.add_imu(int(sy.imu_t_ns[i]), sy.accel[i], sy.gyro[i])
        elif kind == 1:
            z = sy.fix_enu[i] + (np.array([25.0, 0.0, 0.0]) if 20 <= i <= 25 else 0.0)
            r = f.add_fix(int(sy.fix_t_ns[i]), z, cov, status=2, covariance_type=2)
        else:
            r = f.add_odometry(int(sy.odom_t_ns[i]), sy.odom_speed[i])
        out.append(None if r is None else r.reason)
    return out


@pytest.mark.parametrize("tau", [0.0, 20.0])
def test_store_without_copies_gives_the_same_numbers(tau):
    sy = gs.make(gs.turning(speed=8.0, radius=40.0, straight_s=3.0), duration_s=14.0,
                 gnss_lever=LEVER, seed=5, accel_noise=0.002, gyro_noise=5e-5,
                 odom_hz=20.0)
    cfg = FusionConfig(accel_noise=0.005, gyro_noise=1e-4, gnss_error_tau_s=tau,
                       odometry_mode="always", store_for_smoothing=True)
    runs = []
    for cls in (GnssInsFusion, _Copying):
        f = cls(cfg, gnss_lever_arm_m=LEVER)
        reasons = _feed(f, sy)
        runs.append((f, reasons, f.smooth(), f.trajectory()))
    (f0, r0, s0, t0), (f1, r1, s1, t1) = runs
    assert r0 == r1 and "innovation_gate" in r0
    assert f0.stats.get("gate_resets", 0) >= 1 and f0.stats["fix"] > 20
    assert f0.stats["odom"] > 100
    for a, b in ((s0, s1), (t0, t1)):
        for name in ("stamps_ns", "positions", "velocities", "R_map_base", "sigmas",
                     "cov_pose"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for k in _KEYS:
        assert all(np.array_equal(x, y) for x, y in zip(f0._store[k], f1._store[k])), k


def test_lazy_history_and_in_place_F_give_the_old_numbers():
    """With the smoother's store the history keeps P itself and takes the pose blocks only
    when asked (the old code took them every epoch), and F's blocks are filled in place:
    the trajectory and every step's F are the old expressions' bits."""
    from lidar_registration.gnss_ins import _History

    sy = gs.make(gs.turning(speed=8.0, radius=40.0, straight_s=3.0), duration_s=10.0,
                 gnss_lever=LEVER, seed=7, accel_noise=0.002, gyro_noise=5e-5,
                 odom_hz=20.0)
    cfg = FusionConfig(accel_noise=0.005, gyro_noise=1e-4, odometry_mode="always",
                       store_for_smoothing=True)
    lazy = GnssInsFusion(cfg, gnss_lever_arm_m=LEVER)
    eager = GnssInsFusion(cfg, gnss_lever_arm_m=LEVER)
    eager._hist = _History(lazy_cov=False)
    assert lazy._hist.lazy_cov and not eager._hist.lazy_cov

    checked = []

    class _CheckF(GnssInsFusion):
        def _propagate(self, t, a_m, w_m):
            n = len(self._store["Fb"]) if self._store is not None else 0
            super()._propagate(t, a_m, w_m)
            if self._store is None or len(self._store["Fb"]) == n:
                return
            S, R_mid, dt = self._store["Fb"][-1]
            F = self.kf.F
            old = np.eye(self.nx)
            old[0:3, 3:6] = np.eye(3) * dt
            old[0:3, 6:9] = -0.5 * dt * dt * S
            old[3:6, 6:9] = -S * dt
            old[3:6, 9:12] = -R_mid * dt
            old[0:3, 9:12] = -0.5 * dt * dt * R_mid
            old[6:9, 12:15] = -R_mid * dt
            assert np.array_equal(F, old) and np.array_equal(np.signbit(F), np.signbit(old))
            checked.append(t)

    check = _CheckF(cfg, gnss_lever_arm_m=LEVER)
    for f in (lazy, eager, check):
        _feed(f, sy)
    assert len(checked) > 1000 and lazy.stats["fix"] > 20
    a, b = lazy.trajectory(), eager.trajectory()
    for name in ("stamps_ns", "positions", "velocities", "R_map_base", "sigmas", "cov_pose"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(lazy.smooth().positions, eager.smooth().positions)
