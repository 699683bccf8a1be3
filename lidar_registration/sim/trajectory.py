"""The true vehicle trajectory: smooth splines of position and ZYX Euler angles in time.

Positions and attitude are C2 cubic splines on a 1 kHz grid, so velocity, acceleration and
angular rate are analytic derivatives of the very functions the poses come from: the IMU
readings integrate back to the poses exactly (up to the integration scheme).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

GRAVITY = 9.80665
G_ENU = np.array([0.0, 0.0, -GRAVITY])
BASE_HEIGHT_M = 0.6  # base_link (IMU) above the ground


def speed_profile(centerline, duration_s, cruise_mps, stationary_start_s, stationary,
                  slow_zones=(), a_lat_max=2.5, a_max=2.0, a_min=-3.0, dt=1e-3,
                  initial_speed=0.0, s_start=0.0, stops=()):
    """Arc length s(t), speed v(t), longitudinal acceleration a(t) on a dt grid.

    A lookahead speed controller: the target is the cruise speed capped by the curvature
    ahead (lateral acceleration a_lat_max) and by slow zones [(s0, s1, v)], tracked with
    bounded acceleration and a first-order jerk limit. ``stops`` [(station, dwell_s)]: the
    vehicle brakes (<= 2 m/s^2) to a standstill at each station and waits dwell_s.
    """
    n = int(np.ceil((duration_s + 2.0) / dt)) + 1
    t = np.arange(n) * dt
    s = np.zeros(n)
    v = np.zeros(n)
    a = np.zeros(n)
    if stationary:
        return t, s + s_start, v, a
    kap = np.abs(centerline.kappa)
    v_curve = np.sqrt(a_lat_max / np.maximum(kap, 1e-6))
    v_cap = np.minimum(v_curve, cruise_mps)
    for s0, s1, vz in slow_zones:
        sel = (centerline.s >= s0) & (centerline.s <= s1)
        v_cap[sel] = np.minimum(v_cap[sel], vz)
    # Backward pass: make the cap reachable with comfortable braking (v^2 = v1^2 + 2 b ds).
    b = 2.0
    ds = centerline.ds
    for i in range(len(v_cap) - 2, -1, -1):
        v_cap[i] = min(v_cap[i], np.sqrt(v_cap[i + 1] ** 2 + 2 * b * ds))
    si, vi, ai = s_start, 0.0, 0.0
    if stationary_start_s <= 0.0:
        vi = float(initial_speed)
    s[0], v[0] = si, vi
    pending = sorted((float(st), float(dw)) for st, dw in stops if st > s_start + 1.0)
    hold_until = -1.0
    for k in range(1, n):
        if t[k] < stationary_start_s or t[k] < hold_until:
            s[k] = si
            continue
        target = np.interp(si + vi * 0.5, centerline.s, v_cap)
        a_cmd = np.clip(1.2 * (target - vi), a_min, a_max)
        tau = 0.4
        braking = False
        if pending and pending[0][0] - si < -2.0:
            pending.pop(0)                               # overshot: forget that stop
        if pending:
            d = pending[0][0] - si
            if vi ** 2 / (2 * 1.5) >= d - 0.5:          # constant-deceleration stop
                braking = True
                a_cmd = -min(vi ** 2 / (2 * max(d, 0.1)) + 0.4, -a_min)
                tau = 0.15
        ai += (a_cmd - ai) * dt / tau
        vi += ai * dt
        if vi <= 0.0:                                   # velocity stays continuous
            vi = 0.0
            ai = max(ai, 0.0)
            if braking:
                hold_until = t[k] + pending.pop(0)[1]
                ai = 0.0
        si += vi * dt
        s[k], v[k], a[k] = si, vi, ai
    return t, s, v, a


def _damped(x, dt, tau):
    """Two cascaded causal first-order lags (time constant tau) starting at rest."""
    alpha = dt / (tau + dt)
    y = lfilter([alpha], [1.0, alpha - 1.0], x)
    return lfilter([alpha], [1.0, alpha - 1.0], y)


class Trajectory:
    """T_map_base(t) for t in seconds since the drive start (true clock)."""

    def __init__(self, t, position, euler_zyx):
        """t (N,), position (N, 3) ENU, euler_zyx (N, 3) = yaw, pitch, roll (rad, unwrapped)."""
        self.t0, self.t1 = float(t[0]), float(t[-1])
        self._pos = CubicSpline(t, position, axis=0)
        self._eul = CubicSpline(t, euler_zyx, axis=0)
        self._vel = self._pos.derivative(1)
        self._acc = self._pos.derivative(2)
        self._eul_rate = self._eul.derivative(1)

    @classmethod
    def from_centerline(cls, centerline, terrain, t, s, v, a, lane_offset_m=0.0):
        """Drive along ``centerline`` at ``lane_offset_m`` with the arc length profile s(t)."""
        xy, psi, kappa = centerline.at(s)
        xy = centerline.offset(s, lane_offset_m)
        h = terrain.height(xy[:, 0], xy[:, 1])
        gx, gy = terrain.gradient(xy[:, 0], xy[:, 1])
        slope_fwd = gx * np.cos(psi) + gy * np.sin(psi)
        slope_left = -gx * np.sin(psi) + gy * np.cos(psi)
        # Suspension: a causal, critically damped response (two first-order lags of 0.12 s),
        # so the attitude stays C2 and nothing moves before the vehicle does.
        dt = float(t[1] - t[0])
        a_susp = _damped(a, dt, 0.12)
        lat_susp = _damped(v ** 2 * kappa, dt, 0.12)
        pitch = -np.arctan(slope_fwd) - 0.003 * a_susp      # nose dips when braking
        roll = np.arctan(slope_left) + 0.004 * lat_susp     # body rolls out of the turn
        euler = np.column_stack([psi, pitch, roll])
        R = Rotation.from_euler("ZYX", euler)
        ground = np.column_stack([xy, h])
        position = ground + R.apply([0.0, 0.0, BASE_HEIGHT_M])
        return cls(t, position, euler)

    # --- evaluation (all vectorised over t) ---
    def position(self, t):
        """Base position (N, 3) ENU."""
        return self._pos(t)

    def rotation(self, t) -> Rotation:
        """R_map_base at t."""
        return Rotation.from_euler("ZYX", self._eul(t))

    def rotation_matrices(self, t) -> np.ndarray:
        """R_map_base (N, 3, 3), straight from the ZYX angles (fast path for ray casting)."""
        e = np.atleast_2d(self._eul(t))
        cy, sy = np.cos(e[:, 0]), np.sin(e[:, 0])
        cp, sp = np.cos(e[:, 1]), np.sin(e[:, 1])
        cr, sr = np.cos(e[:, 2]), np.sin(e[:, 2])
        R = np.empty((len(e), 3, 3))
        R[:, 0, 0] = cy * cp
        R[:, 0, 1] = cy * sp * sr - sy * cr
        R[:, 0, 2] = cy * sp * cr + sy * sr
        R[:, 1, 0] = sy * cp
        R[:, 1, 1] = sy * sp * sr + cy * cr
        R[:, 1, 2] = sy * sp * cr - cy * sr
        R[:, 2, 0] = -sp
        R[:, 2, 1] = cp * sr
        R[:, 2, 2] = cp * cr
        return R

    def euler(self, t):
        """(N, 3) yaw, pitch, roll."""
        return self._eul(t)

    def velocity(self, t):
        """Base velocity (N, 3) ENU."""
        return self._vel(t)

    def acceleration(self, t):
        """Base acceleration (N, 3) ENU."""
        return self._acc(t)

    def angular_rate_body(self, t):
        """True angular rate of base_link w.r.t. ENU, in base_link (N, 3) rad/s."""
        e = np.atleast_2d(self._eul(t))
        de = np.atleast_2d(self._eul_rate(t))
        th, ph = e[:, 1], e[:, 2]
        dpsi, dth, dph = de[:, 0], de[:, 1], de[:, 2]
        return np.column_stack([
            dph - dpsi * np.sin(th),
            dth * np.cos(ph) + dpsi * np.sin(ph) * np.cos(th),
            dpsi * np.cos(ph) * np.cos(th) - dth * np.sin(ph),
        ])

    def specific_force_body(self, t):
        """True specific force (a - g) in base_link (N, 3) m/s^2."""
        return self.rotation(t).inv().apply(np.atleast_2d(self._acc(t)) - G_ENU)

    def pose_matrices(self, t) -> np.ndarray:
        """T_map_base (N, 4, 4)."""
        t = np.atleast_1d(t)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = self.rotation(t).as_matrix()
        T[:, :3, 3] = self.position(t)
        return T
