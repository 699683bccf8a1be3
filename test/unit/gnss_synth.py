"""Independent synthetic kinematics for the GNSS/INS tests (not the package simulator).

A trajectory is given by position ``p(t)`` (vectorised, ENU) and attitude from the
velocity direction (car-like: yaw along the track, constant roll/pitch). IMU samples
are the exact specific force ``R^T (a - g)`` and body rate (central differences of
the analytic functions, h = 1e-4 s) plus optional white noise and constant biases.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

G0 = 9.80665
T0_NS = 1_700_000_000_000_000_000


@dataclass
class Synth:
    imu_t_ns: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    fix_t_ns: np.ndarray
    fix_enu: np.ndarray
    fix_sigma: float
    truth_t_ns: np.ndarray
    truth_p: np.ndarray
    truth_R: np.ndarray
    truth_v: np.ndarray
    odom_t_ns: np.ndarray
    odom_speed: np.ndarray


def _attitude(p_fn, t, yaw0, roll, pitch, h=1e-4):
    v = (p_fn(t + h) - p_fn(t - h)) / (2 * h)
    speed = np.hypot(v[:, 0], v[:, 1])
    yaw = np.where(speed > 1e-6, np.arctan2(v[:, 1], v[:, 0]), yaw0)
    return Rotation.from_euler("ZYX", np.stack([yaw, np.full_like(yaw, pitch),
                                                np.full_like(yaw, roll)], axis=1))


def make(p_fn, duration_s=60.0, imu_hz=200.0, fix_hz=5.0, fix_sigma=0.02,
         accel_noise=0.0, gyro_noise=0.0, accel_bias=(0, 0, 0), gyro_bias=(0, 0, 0),
         gnss_lever=(0.0, 0.0, 0.0), outage=None, yaw0=0.0, roll=0.0, pitch=0.0,
         odom_hz=0.0, seed=0) -> Synth:
    """Sample a drive; ``outage=(start_s, end_s)`` removes fixes in that window."""
    rng = np.random.default_rng(seed)
    h = 1e-4
    t = np.arange(0.0, duration_s, 1.0 / imu_hz)
    p = p_fn(t)
    a = (p_fn(t + h) - 2 * p + p_fn(t - h)) / h**2
    v = (p_fn(t + h) - p_fn(t - h)) / (2 * h)
    R = _attitude(p_fn, t, yaw0, roll, pitch)
    Rm = _attitude(p_fn, t - h, yaw0, roll, pitch)
    Rp = _attitude(p_fn, t + h, yaw0, roll, pitch)
    gyro = (Rm.inv() * Rp).as_rotvec() / (2 * h)
    accel = R.inv().apply(a + np.array([0, 0, G0]))
    n = len(t)
    if accel_noise:
        accel = accel + rng.normal(0, accel_noise * np.sqrt(imu_hz), (n, 3))
    if gyro_noise:
        gyro = gyro + rng.normal(0, gyro_noise * np.sqrt(imu_hz), (n, 3))
    accel = accel + np.asarray(accel_bias)
    gyro = gyro + np.asarray(gyro_bias)
    tf = np.arange(0.0, duration_s, 1.0 / fix_hz)
    if outage is not None:
        tf = tf[(tf < outage[0]) | (tf >= outage[1])]
    Rf = _attitude(p_fn, tf, yaw0, roll, pitch)
    fix = p_fn(tf) + Rf.apply(np.asarray(gnss_lever, float)) + rng.normal(0, fix_sigma,
                                                                          (len(tf), 3))
    to = np.arange(0.0, duration_s, 1.0 / odom_hz) if odom_hz else np.zeros(0)
    if len(to):
        vo = (p_fn(to + h) - p_fn(to - h)) / (2 * h)
        speed = np.linalg.norm(vo, axis=1)
    else:
        speed = np.zeros(0)
    ns = lambda x: T0_NS + np.round(x * 1e9).astype(np.int64)  # noqa: E731
    return Synth(ns(t), accel, gyro, ns(tf), fix, fix_sigma, ns(t), p, R.as_matrix(), v,
                 ns(to), speed)


def straight(speed=10.0, heading_deg=30.0, accel=0.0):
    c, s = np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))

    def p_fn(t):
        x = speed * t + 0.5 * accel * t**2
        return np.stack([c * x, s * x, 0.05 * x * 0 + 1.0 + 0 * t], axis=1)
    return p_fn


def turning(speed=8.0, radius=40.0, straight_s=4.0):
    """Straight for ``straight_s`` then a constant-radius left turn (C1 join)."""
    L = speed * straight_s

    def p_fn(t):
        t = np.asarray(t, float)
        s = speed * t
        th = np.maximum(s - L, 0.0) / radius
        x = np.where(s < L, s, L + radius * np.sin(th))
        y = np.where(s < L, 0.0, radius * (1 - np.cos(th)))
        z = 0.3 * np.sin(0.05 * t)
        return np.stack([x, y, z], axis=1)
    return p_fn


def static(pos=(3.0, -2.0, 1.0)):
    def p_fn(t):
        return np.tile(np.asarray(pos, float), (len(np.atleast_1d(t)), 1))
    return p_fn


def feed(fusion, sy: Synth, fix_cov=True, odom=False):
    """Feed a synth drive in time order; returns the list of rejections."""
    events = [(int(t), 0, i) for i, t in enumerate(sy.imu_t_ns)]
    events += [(int(t), 1, i) for i, t in enumerate(sy.fix_t_ns)]
    if odom:
        events += [(int(t), 2, i) for i, t in enumerate(sy.odom_t_ns)]
    events.sort()
    rej = []
    cov = np.eye(3) * sy.fix_sigma**2
    for t, kind, i in events:
        if kind == 0:
            r = fusion.add_imu(t, sy.accel[i], sy.gyro[i])
        elif kind == 1:
            r = fusion.add_fix(t, sy.fix_enu[i], cov if fix_cov else None,
                               status=2, covariance_type=2 if fix_cov else 0)
        else:
            r = fusion.add_odometry(t, sy.odom_speed[i])
        if r is not None:
            rej.append(r)
    return rej


def errors(traj, sy: Synth):
    """Position error (N,) [m], yaw error (N,) [deg] of a NavTrajectory vs truth."""
    idx = np.searchsorted(sy.truth_t_ns, traj.stamps_ns)
    ok = (idx < len(sy.truth_t_ns)) & (sy.truth_t_ns[np.minimum(idx, len(idx) and
                                                              len(sy.truth_t_ns) - 1)]
                                       == traj.stamps_ns)
    idx = idx[ok]
    dp = traj.positions[ok] - sy.truth_p[idx]
    Rerr = Rotation.from_matrix(traj.R_map_base[ok]) * Rotation.from_matrix(
        sy.truth_R[idx]).inv()
    yaw = np.degrees(Rerr.as_euler("ZYX")[:, 0])
    return traj.stamps_ns[ok], np.linalg.norm(dp, axis=1), yaw, dp
