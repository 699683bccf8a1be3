"""GNSS/INS filter against independent synthetic kinematics (test/unit/gnss_synth.py)."""

from __future__ import annotations

import math

import gnss_synth as gs
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration.gnss_ins import FusionConfig, GnssInsFusion

LEVER = (-0.3, 0.1, 1.2)
NOISY = dict(accel_noise=0.002, gyro_noise=5e-5, accel_bias=(0.01, -0.01, 0.02),
             gyro_bias=(1e-4, -1e-4, 2e-4))
CFG = dict(accel_noise=0.005, gyro_noise=1e-4)


def _run(p_fn, duration=30.0, cfg=None, lever=LEVER, **kw):
    sy = gs.make(p_fn, duration_s=duration, gnss_lever=lever, seed=3, **{**NOISY, **kw})
    fusion = GnssInsFusion(cfg or FusionConfig(**CFG), gnss_lever_arm_m=lever)
    rej = gs.feed(fusion, sy)
    return sy, fusion, rej


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_static_holds_position_with_known_yaw():
    cfg = FusionConfig(**CFG, initial_yaw_deg=40.0)
    sy, f, rej = _run(gs.static(), duration=20.0, cfg=cfg, yaw0=math.radians(40.0),
                      pitch=math.radians(3.0), roll=math.radians(-2.0), lever=(0, 0, 1.2))
    assert not rej
    assert f.init_info["yaw_source"] == "config"
    # static alignment: roll/pitch from gravity
    assert f.init_info["pitch_deg"] == pytest.approx(3.0, abs=0.2)
    assert f.init_info["roll_deg"] == pytest.approx(-2.0, abs=0.2)
    tr = f.trajectory()
    _, ep, ey, _ = gs.errors(tr, sy)
    assert _rms(ep[-2000:]) < 0.015  # 100 fixes of 2 cm noise averaged
    assert np.linalg.norm(f.v) < 0.02
    # heading is unobservable at rest: its error must stay inside the filter's own 3 sigma
    assert abs(ey[-1]) < 3 * np.degrees(tr.sigmas[-1, 5])


def test_static_without_heading_source_waits():
    sy = gs.make(gs.static(), duration_s=5.0, gnss_lever=LEVER)
    f = GnssInsFusion(FusionConfig(**CFG), gnss_lever_arm_m=LEVER)
    assert not gs.feed(f, sy)
    assert not f.initialised  # no motion, no yaw: it must not invent a heading


def test_straight_line_heading_from_track():
    sy, f, rej = _run(gs.straight(speed=10.0, heading_deg=30.0))
    assert not rej
    assert f.init_info["yaw_source"] == "gnss_track"
    assert f.init_info["yaw_deg"] == pytest.approx(30.0, abs=1.0)
    ts, ep, ey, _ = gs.errors(f.trajectory(), sy)
    late = ts - ts[0] > 5e9
    assert _rms(ep[late]) < 0.03
    # yaw is weakly observable on a straight line: the error stays inside the filter's 3 sigma
    yaw_sigma = np.degrees(f.trajectory().sigmas[-1, 5])
    assert abs(ey[-1]) < 3 * yaw_sigma + 0.1


def test_turning_estimates_heading_and_gyro_bias():
    sy, f, rej = _run(gs.turning(), duration=40.0)
    assert not rej
    ts, ep, ey, _ = gs.errors(f.trajectory(), sy)
    late = ts - ts[0] > 10e9
    assert _rms(ep[late]) < 0.03
    assert _rms(ey[late]) < 0.5
    sigma_bgz = math.sqrt(f.covariance[14, 14])
    assert sigma_bgz < 0.1 * 0.002  # learnt: a tenth of the initial sigma
    assert abs(f.bg[2] - 2e-4) < 3 * sigma_bgz


def test_lever_arm_is_applied():
    sy, f_ok, _ = _run(gs.turning(), duration=30.0)
    f_bad = GnssInsFusion(FusionConfig(**CFG), gnss_lever_arm_m=(0, 0, 0))
    gs.feed(f_bad, sy)
    _, e_ok, _, _ = gs.errors(f_ok.trajectory(), sy)
    _, e_bad, _, dp_bad = gs.errors(f_bad.trajectory(), sy)
    assert _rms(e_ok[-1000:]) < 0.03
    assert _rms(e_bad[-1000:]) > 0.5  # ignoring a 1.2 m vertical lever puts the base 1.2 m up


@pytest.mark.parametrize("tau", [0.0, 2.0])
def test_outage_dead_reckoning_and_smoothing(tau):
    """Dead reckoning through a 10 s outage and its smoothing, also with the Gauss-Markov
    GNSS error state (18 states, the smoother carries them)."""
    cfg = FusionConfig(**CFG, store_for_smoothing=True, gnss_error_tau_s=tau)
    sy, f, rej = _run(gs.turning(), duration=40.0, cfg=cfg, outage=(20.0, 30.0))
    assert not rej
    assert len(f.outages) == 1 and f.outages[0][1] > 0
    assert f.rejoin_jumps and f.rejoin_jumps[0]["outage_s"] == pytest.approx(10.2, abs=0.3)
    tr = f.trajectory()
    ts, ep, _, _ = gs.errors(tr, sy)
    rel = (ts - gs.T0_NS) * 1e-9
    pos_sig = np.linalg.norm(tr.sigmas[:, :3], axis=1)
    before = (rel > 15) & (rel < 19.8)
    end = (rel > 29.5) & (rel < 29.99)
    assert pos_sig[end].mean() > 5 * pos_sig[before].mean()  # covariance grows
    assert ep[end].mean() > ep[before].mean()                 # and so does the error
    assert np.all(ep[end] < 3 * pos_sig[end] + 0.05)          # consistently
    sm = f.smooth()
    _, eps, _, _ = gs.errors(sm, sy)
    rel_s = (sm.stamps_ns - gs.T0_NS) * 1e-9
    out_s = (rel_s > 20) & (rel_s < 30)
    out_f = (rel > 20) & (rel < 30)
    assert _rms(eps[out_s]) < 0.5 * _rms(ep[out_f])
    assert _rms(eps[out_s]) < 0.05


def test_odometry_bridges_outage_better_than_imu_alone():
    kw = dict(accel_noise=0.02, gyro_noise=5e-4, accel_bias=(0.1, -0.08, 0.05),
              gyro_bias=(1e-3, -1e-3, 2e-3), odom_hz=20.0, outage=(20.0, 30.0))
    sy = gs.make(gs.turning(), duration_s=32.0, gnss_lever=LEVER, seed=5, **kw)
    res = {}
    for mode in ("never", "outage"):
        f = GnssInsFusion(FusionConfig(accel_noise=0.03, gyro_noise=1e-3,
                                       odometry_mode=mode), gnss_lever_arm_m=LEVER)
        assert not gs.feed(f, sy, odom=mode != "never")
        ts, ep, _, _ = gs.errors(f.trajectory(), sy)
        rel = (ts - gs.T0_NS) * 1e-9
        res[mode] = ep[(rel > 29.0) & (rel < 30.0)].mean()
    assert res["outage"] < 0.5 * res["never"]


def test_imu_mounting_rotation():
    """An IMU mounted rotated (Husky style) gives the same solution once configured."""
    sy = gs.make(gs.turning(), duration_s=25.0, gnss_lever=LEVER, seed=3, **NOISY)
    R_base_imu = Rotation.from_euler("xyz", [90.0, 0.0, -90.0], degrees=True)
    acc_imu = R_base_imu.inv().apply(sy.accel)
    gyr_imu = R_base_imu.inv().apply(sy.gyro)
    sy.accel, sy.gyro = acc_imu, gyr_imu
    f = GnssInsFusion(FusionConfig(**CFG, imu_rotation_rpy_deg=[90.0, 0.0, -90.0]),
                      gnss_lever_arm_m=LEVER)
    assert not gs.feed(f, sy)
    _, ep, ey, _ = gs.errors(f.trajectory(), sy)
    assert _rms(ep[-2000:]) < 0.03 and _rms(ey[-2000:]) < 0.5


# ----------------------------------------------------------------- bad inputs
def _started():
    sy = gs.make(gs.straight(), duration_s=8.0, gnss_lever=LEVER, seed=1)
    f = GnssInsFusion(FusionConfig(**CFG), gnss_lever_arm_m=LEVER)
    gs.feed(f, sy)
    assert f.initialised
    return sy, f


def test_nan_fix_rejected():
    _, f = _started()
    r = f.add_fix(f.t_ns, [np.nan, 1.0, 2.0], np.eye(3) * 0.01)
    assert r is not None and r.reason == "non_finite"


def test_nan_height_gives_horizontal_update():
    sy, f = _started()
    n = f.stats["fix_2d"]
    z = f.p + f.R @ np.asarray(LEVER)
    assert f.add_fix(f.t_ns, [z[0], z[1], np.nan], np.eye(3) * 1e-4) is None
    assert f.stats["fix_2d"] == n + 1 and np.all(np.isfinite(f.p))


def test_no_fix_status_rejected():
    _, f = _started()
    r = f.add_fix(f.t_ns, f.p, np.eye(3) * 0.01, status=-1)
    assert r is not None and r.reason == "no_fix"


def test_unknown_covariance_uses_status_default():
    cfg = FusionConfig(**CFG, fix_sigma_unknown_m=[3.0, 1.0, 0.05])
    f = GnssInsFusion(cfg)
    assert f._fix_covariance(None, 2, 0)[0, 0] == pytest.approx(0.05**2)
    assert f._fix_covariance(np.eye(3) * 9.0, 0, 0)[0, 0] == pytest.approx(9.0)  # type 0
    assert f._fix_covariance(np.full(9, np.nan), 1, 2)[0, 0] == pytest.approx(1.0)
    sy = gs.make(gs.turning(), duration_s=20.0, gnss_lever=LEVER, seed=2)
    f = GnssInsFusion(cfg, gnss_lever_arm_m=LEVER)
    assert not gs.feed(f, sy, fix_cov=False)
    assert f.stats["fix_covariance_defaulted"] == len(sy.fix_t_ns)
    _, ep, _, _ = gs.errors(f.trajectory(), sy)
    assert _rms(ep[-1000:]) < 0.1


def test_imu_time_backwards_rejected():
    _, f = _started()
    t = f.t_ns
    r = f.add_imu(t - 1_000_000, [0, 0, 9.8], [0, 0, 0])
    assert r is not None and r.reason == "time_backwards"
    r = f.add_imu(t, [0, 0, 9.8], [0, 0, 0])
    assert r is not None and r.reason == "duplicate_stamp"
    r = f.add_imu(t + 5_000_000, [np.nan, 0, 9.8], [0, 0, 0])
    assert r is not None and r.reason == "non_finite"
    assert f.t_ns == t


def test_missing_imu():
    f = GnssInsFusion(FusionConfig(**CFG, max_pending_s=2.0))
    reasons = [f.add_fix(gs.T0_NS + int(i * 0.2e9), [i * 2.0, 0, 0], np.eye(3) * 1e-4)
               for i in range(30)]
    assert not f.initialised
    assert any(r is not None and r.reason == "no_imu" for r in reasons)
    # after initialisation, IMU going silent: fixes far ahead are dropped, not queued forever
    _, f = _started()
    r = f.add_fix(f.t_ns + int(10e9), f.p, np.eye(3) * 1e-4)
    assert r is not None and r.reason == "no_imu"


def test_imu_gap_is_counted_and_covariance_grows():
    _, f = _started()
    s0 = f.trajectory().sigmas[-1, :3].sum()
    t = f.t_ns
    f.add_imu(t + int(2e9), f.R.T @ np.array([0, 0, 9.80665]), [0, 0, 0])
    assert f.stats["imu_gap"] == 1
    assert f.trajectory().sigmas[-1, :3].sum() > s0


def test_outlier_fix_gated():
    _, f = _started()
    z = f.p + f.R @ np.asarray(LEVER) + np.array([30.0, 0, 0])
    r = f.add_fix(f.t_ns, z, np.eye(3) * 1e-4)
    assert r is not None and r.reason == "innovation_gate"


def test_late_fix_uses_history():
    """A fix that arrives after the IMU has moved on is applied against the past state."""
    sy = gs.make(gs.turning(), duration_s=20.0, gnss_lever=LEVER, seed=4, **NOISY)
    f = GnssInsFusion(FusionConfig(**CFG), gnss_lever_arm_m=LEVER)
    ev = [(int(t), 0, i) for i, t in enumerate(sy.imu_t_ns)]
    ev += [(int(t) + int(0.3e9), 1, i) for i, t in enumerate(sy.fix_t_ns)]  # 0.3 s latency
    ev.sort()
    for t_arr, kind, i in ev:
        if kind == 0:
            f.add_imu(t_arr, sy.accel[i], sy.gyro[i])
        else:
            assert f.add_fix(int(sy.fix_t_ns[i]), sy.fix_enu[i], np.eye(3) * 4e-4) is None
    _, ep, _, _ = gs.errors(f.trajectory(), sy)
    assert _rms(ep[-1000:]) < 0.05


def test_config_validation():
    with pytest.raises(ValueError):
        FusionConfig(accel_noise=-1.0)
    with pytest.raises(ValueError):
        FusionConfig(odometry_mode="sometimes")


def test_alignment_while_turning_removes_centripetal_force():
    """Starting in a steady turn: the mean specific force is not gravity alone."""
    sy = gs.make(gs.turning(speed=8.0, radius=40.0, straight_s=0.0), duration_s=12.0,
                 gnss_lever=LEVER, seed=6, fix_sigma=0.01)
    f = GnssInsFusion(FusionConfig(**CFG, initial_yaw_deg=0.0), gnss_lever_arm_m=LEVER)
    assert not gs.feed(f, sy)
    assert abs(f.init_info["roll_deg"]) < 1.0  # 9 deg without the w x v correction
    _, ep, _, _ = gs.errors(f.trajectory(), sy)
    assert _rms(ep[-500:]) < 0.03


def test_gate_lockout_recovers():
    """After a wrong jump (e.g. a fix-frame change), repeated gated fixes re-anchor."""
    _, f = _started()
    t = f.t_ns
    accel_rest = f.R.T @ np.array([0.0, 0.0, 9.80665])
    shift = np.array([25.0, 0.0, 0.0])
    reasons = []
    for k in range(1, 12):
        tk = t + k * 200_000_000
        for j in range(1, 41):
            f.add_imu(t + (k - 1) * 200_000_000 + j * 5_000_000, accel_rest, np.zeros(3))
        r = f.add_fix(tk, f.p + f.R @ np.asarray(LEVER) + shift * (k > 0), np.eye(3) * 1e-4)
        reasons.append(None if r is None else r.reason)
    assert reasons[:4] == ["innovation_gate"] * 4
    assert f.stats.get("gate_resets", 0) >= 1
    assert None in reasons[4:]


def test_gauss_markov_gnss_error_keeps_the_covariance_honest():
    """RTK-like fixes whose error is correlated over 2 s (sigma 2 cm), vehicle at rest: the
    white-noise model averages the 150 fixes as if independent (its sigma ~1 cm, its error
    up to 2 cm here); the Gauss-Markov error state (``gnss_error_tau_s``) keeps a larger
    sigma that covers the error (measured: sigma 16 / 16 / 15 mm, error 3-4 mm)."""
    import dataclasses

    sy = gs.make(gs.static(), duration_s=30.0, fix_sigma=0.02, seed=5, yaw0=0.7,
                 gnss_lever=(0, 0, 1.2), **NOISY)
    rng = np.random.default_rng(11)
    phi = math.exp(-0.2 / 2.0)                         # 5 Hz fixes, tau 2 s
    err = np.zeros((len(sy.fix_t_ns), 3))
    e = 0.02 * rng.standard_normal(3)
    for k in range(len(err)):
        e = phi * e + 0.02 * math.sqrt(1 - phi * phi) * rng.standard_normal(3)
        err[k] = e
    truth_fix = sy.fix_enu - (sy.fix_enu - sy.fix_enu.mean(axis=0))  # static antenna
    sy = dataclasses.replace(sy, fix_enu=truth_fix + err)
    out = {}
    for tau in (0.0, 2.0):
        f = GnssInsFusion(FusionConfig(**CFG, initial_yaw_deg=math.degrees(0.7),
                                       gnss_error_tau_s=tau), gnss_lever_arm_m=(0, 0, 1.2))
        # fixes + GNSS velocity (zero, 2 cm/s: the receiver sees the vehicle stand still)
        ev = [(int(t), 0, i) for i, t in enumerate(sy.imu_t_ns)]
        ev += [(int(t), 1, i) for i, t in enumerate(sy.fix_t_ns)]
        for t, kind, i in sorted(ev):
            if kind == 0:
                assert f.add_imu(t, sy.accel[i], sy.gyro[i]) is None
            else:
                assert f.add_fix(t, sy.fix_enu[i], np.eye(3) * 4e-4, status=2,
                                 covariance_type=2) is None
                assert f.add_velocity(t, np.zeros(3), np.eye(3) * 4e-4) is None
        tr = f.trajectory()
        _, _, _, dp = gs.errors(tr, sy)
        out[tau] = (np.abs(dp[-1]), tr.sigmas[-1, :3])
    (e_w, s_w), (e_gm, s_gm) = out[0.0], out[2.0]
    assert np.all(s_gm > 1.4 * s_w) and np.all(s_gm > 0.01)
    assert np.all(e_gm < 3 * s_gm)                     # the GM sigma covers the error
    assert np.linalg.norm(e_gm) < 2 * np.linalg.norm(e_w) + 0.005   # no worse an estimate


def test_gauss_markov_error_estimate_decays_between_fixes():
    """The GNSS error estimate is a Gauss-Markov process: without fixes its nominal value
    decays as exp(-t / tau) (a re-anchoring after an outage must not leave a lasting
    offset in the GNSS error state, which would shift every later position)."""
    sy = gs.make(gs.straight(), duration_s=8.0, gnss_lever=LEVER, seed=1)
    f = GnssInsFusion(FusionConfig(**CFG, gnss_error_tau_s=2.0), gnss_lever_arm_m=LEVER)
    gs.feed(f, sy)
    assert f.initialised and f.nx == 18
    f.gb = np.array([0.3, -0.2, 0.1])
    t, dt = int(sy.imu_t_ns[-1]), 5_000_000
    for k in range(1, 801):                                # 4 s of IMU, no fixes
        assert f.add_imu(t + k * dt, sy.accel[-1], sy.gyro[-1]) is None
    assert np.allclose(f.gb, np.array([0.3, -0.2, 0.1]) * np.exp(-4.0 / 2.0), rtol=1e-3)
    assert GnssInsFusion(FusionConfig(**CFG)).nx == 15     # off by default: 15 states
    with pytest.raises(ValueError):
        FusionConfig(gnss_error_tau_s=-1.0)
    with pytest.raises(ValueError):
        FusionConfig(gnss_error_correlated_fraction=1.0)


@pytest.mark.parametrize("zupt", [0.0, 0.01])
def test_zero_velocity_update_learns_gyro_bias_at_rest(zupt):
    # at rest with a known heading: without ZUPT/ZARU the gyro bias is unobservable (it
    # stays at its prior); with them the odometry's zero speed gives v = 0 and the mean
    # gyro rate gives the bias of all three axes
    cfg = FusionConfig(**CFG, initial_yaw_deg=40.0, zupt_speed_mps=zupt)
    sy = gs.make(gs.static(), duration_s=20.0, gnss_lever=(0, 0, 1.2), seed=3,
                 yaw0=math.radians(40.0),
                 odom_hz=20.0, **NOISY)
    f = GnssInsFusion(cfg, gnss_lever_arm_m=(0, 0, 1.2))
    assert not gs.feed(f, sy, odom=True)
    err = np.abs(f.bg - np.asarray(NOISY["gyro_bias"]))
    if zupt:
        assert f.stats["zupt"] > 300
        # sigma of the mean rate over ~19 s: gyro_noise / sqrt(T) ~ 2.3e-5 rad/s
        assert np.all(err < 1e-4 / 2)
        assert np.linalg.norm(f.v) < 0.005
    else:
        assert f.stats["zupt"] == 0
        assert np.all(err[2] > 1e-4)   # heading-axis bias: no information without motion


def test_zupt_skipped_when_imu_is_not_still():
    # odometry says 0 while the IMU turns (wheel slip, a turntable): no zero-rate update
    cfg = FusionConfig(**CFG, zupt_speed_mps=0.01)
    sy = gs.make(gs.turning(), duration_s=12.0, gnss_lever=LEVER, seed=3, odom_hz=20.0)
    sy.odom_speed[:] = 0.0
    f = GnssInsFusion(cfg, gnss_lever_arm_m=LEVER)
    gs.feed(f, sy, odom=True)
    assert f.stats.get("zupt_not_still", 0) > 0


def test_batched_process_noise_equals_the_per_step_one():
    for tau in (0.0, 2.0):
        f = GnssInsFusion(FusionConfig(**CFG, gnss_error_tau_s=tau))
        dt = np.array([0.0, 0.005, 0.0025, -1.0, 0.3])
        gbv = np.abs(np.random.default_rng(0).standard_normal((5, 3))) * 1e-4
        Qb = f._Q_batch(dt, gbv)
        for k, d in enumerate(dt):
            ref = f._Q(d, gbv[k]) if d > 0 else np.zeros((f.nx, f.nx))
            np.testing.assert_array_equal(Qb[k], ref)
