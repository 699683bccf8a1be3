"""IMU, GNSS and wheel-odometry models (true signals from the trajectory + error models)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .config import GNSS_GRADE_PARAMS, IMU_GRADE_PARAMS


@dataclass
class ImuData:
    """Samples at ``t_s`` (true clock, s since the drive start)."""

    t_s: np.ndarray
    gyro: np.ndarray           # measured rad/s, base_link
    accel: np.ndarray          # measured specific force m/s^2, base_link
    gyro_true: np.ndarray
    accel_true: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    gyro_sigma: float          # white noise per sample (1 sigma)
    accel_sigma: float


def simulate_imu(traj, t_s, grade, rate_hz, rng) -> ImuData:
    """True angular rate / specific force + white noise + turn-on and random-walk biases."""
    p = IMU_GRADE_PARAMS[grade]
    n = len(t_s)
    gyro_true = traj.angular_rate_body(t_s)
    accel_true = traj.specific_force_body(t_s)
    dt = 1.0 / rate_hz
    g_sig = p["gyro_noise"] * np.sqrt(rate_hz)
    a_sig = p["accel_noise"] * np.sqrt(rate_hz)
    gb = p["gyro_bias0"] * rng.standard_normal(3) + np.cumsum(
        p["gyro_bias_rw"] * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
    ab = p["accel_bias0"] * rng.standard_normal(3) + np.cumsum(
        p["accel_bias_rw"] * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
    gyro = gyro_true + gb + g_sig * rng.standard_normal((n, 3))
    accel = accel_true + ab + a_sig * rng.standard_normal((n, 3))
    return ImuData(t_s, gyro, accel, gyro_true, accel_true, gb, ab, g_sig, a_sig)


@dataclass
class GnssData:
    """Fixes at ``t_s``; position NaN and valid False during outages."""

    t_s: np.ndarray
    llh: np.ndarray            # lat_deg, lon_deg, h_m (reported)
    valid: np.ndarray
    status: int                # NavSatStatus.status when valid
    sigma_enu: np.ndarray      # (3,) reported 1-sigma (E, N, U)
    antenna_enu_true: np.ndarray
    error_enu: np.ndarray      # reported - (offset-applied) true
    vel_enu: np.ndarray        # measured antenna velocity ENU
    vel_sigma: float


def gnss_frame_transform(frame_offset):
    """(R (3, 3), t (3,)) of the deliberate GNSS frame offset (dE, dN, dU, dyaw_deg)."""
    d_e, d_n, d_u, dyaw = frame_offset
    return Rotation.from_euler("z", dyaw, degrees=True).as_matrix(), np.array([d_e, d_n, d_u])


def simulate_gnss(traj, t_s, lever, grade, enu, outage_mask, rng, frame_offset) -> GnssData:
    """Antenna positions + first-order Gauss-Markov error (stationary sigma = the grade's),
    converted to WGS84 through the local ENU origin."""
    p = GNSS_GRADE_PARAMS[grade]
    n = len(t_s)
    R = traj.rotation(t_s)
    antenna = traj.position(t_s) + R.apply(lever)
    omega = traj.angular_rate_body(t_s)
    vel_true = traj.velocity(t_s) + R.apply(np.cross(omega, lever))
    sig = np.array([p["sigma_h"], p["sigma_h"], p["sigma_v"]])
    dt = np.diff(t_s, prepend=t_s[0] - 0.1)
    phi = np.exp(-dt / p["tau_s"])
    err = np.zeros((n, 3))
    e = sig * rng.standard_normal(3)
    w = rng.standard_normal((n, 3))
    for k in range(n):                       # 10 Hz: a short loop
        e = phi[k] * e + sig * np.sqrt(1 - phi[k] ** 2) * w[k]
        err[k] = e
    R_off, t_off = gnss_frame_transform(frame_offset)
    reported = antenna @ R_off.T + t_off + err
    llh = enu.to_geodetic(reported)
    valid = ~outage_mask
    llh[~valid] = np.nan
    vel = vel_true @ R_off.T + p["sigma_vel"] * rng.standard_normal((n, 3))
    return GnssData(t_s, llh, valid, p["status"], sig, antenna, err, vel, p["sigma_vel"])


@dataclass
class OdomData:
    """Planar wheel odometry (odom -> base_link) at ``t_s``."""

    t_s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray          # measured forward speed
    yaw_rate: np.ndarray       # measured yaw rate
    speed_sigma: float
    yaw_rate_sigma: float


def simulate_odometry(traj, t_s, odom_scale, rng) -> OdomData:
    """Forward speed divided by the true odometer scale (true distance = odom_scale x odom
    distance) plus noise, yaw rate with noise and a small bias, dead-reckoned in 2D."""
    R = traj.rotation(t_s)
    v_body = R.inv().apply(traj.velocity(t_s))
    speed_sig, yr_sig = 0.02, 0.003
    moving = np.abs(v_body[:, 0]) > 1e-3
    speed = v_body[:, 0] / odom_scale + moving * speed_sig * rng.standard_normal(len(t_s))
    yaw_rate = traj.angular_rate_body(t_s)[:, 2] + moving * (
        yr_sig * rng.standard_normal(len(t_s)) + 0.001)
    dt = np.diff(t_s, prepend=t_s[0])
    yaw = np.cumsum(yaw_rate * dt)
    xy = np.column_stack([np.cumsum(speed * np.cos(yaw) * dt),
                          np.cumsum(speed * np.sin(yaw) * dt)])
    return OdomData(t_s, xy, yaw, speed, yaw_rate, speed_sig, yr_sig)
