"""GNSS/INS fusion: an error-state Kalman filter (filterpy) in a flat-earth local ENU frame.

Nominal state: position ``p`` and velocity ``v`` of base_link (= the IMU) in the map
frame, attitude ``R_map_base``, accelerometer bias ``b_a`` and gyro bias ``b_g``.
The 15-dimensional error state ``[dp, dv, dtheta, db_a, db_g]`` (``dtheta`` a
map-frame attitude error, ``R = Exp(dtheta) R_hat``) is carried by a
``filterpy.kalman.KalmanFilter`` whose ``F``/``Q`` are rebuilt at every IMU step;
after each measurement update the error is injected into the nominal state and
reset to zero.

Mechanisation (flat earth, ENU, gravity ``g = (0, 0, -g0)``, earth rate neglected),
with the mean of consecutive IMU samples over each interval::

    w = w_m - b_g,  a = f_m - b_a
    R+ = R Exp(w dt),  a_map = R_mid a + g,  p+ = p + v dt + a_map dt^2 / 2,  v+ = v + a_map dt

Error dynamics: ``dp' = dv``, ``dv' = -[R a]x dtheta - R db_a``, ``dtheta' = -R db_g``,
biases random walks.

Updates: GNSS fix at the antenna (``p + R l_gnss``; NavSatFix covariance when
given, a status-dependent default when unknown, chi-square gate), GNSS velocity
(``v + R (w x l_gnss)``), wheel odometry as body-frame forward speed with the
non-holonomic constraint (lateral / vertical body velocity ~ 0); optionally, while the
odometry says the vehicle is stopped and the IMU is still, a zero-velocity update and a
zero-angular-rate update (the mean gyro rate is the gyro bias).

Initialisation: roll/pitch from the mean specific force of the first samples
(static alignment), heading from the first metres of GNSS track (chord direction
at its mid time, back-propagated with the gyro to the start) or from a GNSS
velocity above a speed threshold, or a configured yaw. Until then inputs are
buffered; on initialisation the buffered inputs are replayed, so the trajectory
starts at the first fix.

Outages: prediction continues on the IMU (and odometry), the covariance grows,
``outage_age_s`` is reported; the first fix after an outage is reported with the
size of the correction it caused (``rejoin_jumps``).

Offline: with ``store_for_smoothing`` every epoch keeps ``P``, the F blocks and the
injected corrections, and :meth:`GnssInsFusion.smooth` runs a Rauch-Tung-Striebel
backward pass over them (the same recursion as ``filterpy.kalman.rts_smoother``,
written for an error state whose nominal changes at every epoch).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

from lidar_registration.se3 import PoseTrajectory

__all__ = [
    "STATUS_FIX",
    "STATUS_GBAS_FIX",
    "STATUS_NO_FIX",
    "STATUS_SBAS_FIX",
    "FusionConfig",
    "GnssInsFusion",
    "NavTrajectory",
    "Rejection",
]

log = logging.getLogger(__name__)

STATUS_NO_FIX = -1
STATUS_FIX = 0
STATUS_SBAS_FIX = 1
STATUS_GBAS_FIX = 2

_I3 = np.eye(3)
NX = 15
_P, _V, _TH, _BA, _BG = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15))
#: the GNSS error state (``gnss_error_tau_s > 0``): 18 states instead of 15
_GB = slice(15, 18)
#: the pose block (position, attitude) of the error covariance
_POSE_IX = np.ix_([0, 1, 2, 6, 7, 8], [0, 1, 2, 6, 7, 8])


@dataclass(frozen=True)
class FusionConfig:
    """Noise model and behaviour of the GNSS/INS filter (ROS parameters ``fusion.*``)."""

    gravity_mps2: float = 9.80665
    accel_noise: float = 0.02          # m/s^2/sqrt(Hz)  (velocity random walk)
    gyro_noise: float = 0.0005         # rad/s/sqrt(Hz)  (angle random walk)
    accel_bias_rw: float = 1.0e-4      # m/s^3/sqrt(Hz)
    gyro_bias_rw: float = 1.0e-6       # rad/s^2/sqrt(Hz)
    init_accel_bias_sigma: float = 0.05    # m/s^2
    init_gyro_bias_sigma: float = 0.002    # rad/s
    init_velocity_sigma: float = 0.5       # m/s
    init_roll_pitch_sigma_deg: float = 1.0
    init_yaw_sigma_deg: float = 0.5        # heading source error (plus the fix noise term)
    initial_yaw_deg: float = float("nan")  # known yaw at the first fix (ENU, from east)
    alignment_s: float = 1.0               # window of the static alignment
    heading_init_distance_m: float = 5.0   # track length for the heading
    heading_init_min_speed_mps: float = 1.0  # GNSS velocity usable for the heading
    imu_rotation_rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # default fix sigmas [m] per status FIX, SBAS_FIX, GBAS_FIX when covariance unknown
    fix_sigma_unknown_m: list[float] = field(default_factory=lambda: [3.0, 1.0, 0.05])
    fix_vertical_factor: float = 2.0       # vertical / horizontal sigma when unknown
    fix_min_sigma_m: float = 0.005
    fix_gate_chi2: float = 40.0            # 0 disables the innovation gate
    #: 0: GNSS fix errors white (15 states). > 0: the fix error is modelled as a first-order
    #: Gauss-Markov process with this correlation time (s), 3 more states, so that averaging
    #: many fixes does not shrink the covariance below the receiver's correlated error
    gnss_error_tau_s: float = 0.0
    #: with gnss_error_tau_s > 0: the part of each fix's variance that is correlated (the
    #: rest, floored at fix_min_sigma_m, is white measurement noise)
    gnss_error_correlated_fraction: float = 0.9
    use_gnss_velocity: bool = True
    gnss_velocity_sigma_mps: float = 0.05  # when the message covariance is unknown
    odometry_mode: str = "outage"          # forward speed used: always | outage | never
    odom_sigma_mps: float = 0.05           # when the message covariance is unknown
    nonholonomic_sigma_mps: float = 0.1    # lateral / vertical body speed (0 disables)
    #: zero-velocity / zero-angular-rate update while stationary: an odometry speed
    #: <= zupt_speed_mps with a still IMU (mean rate since the last one <= zupt_max_rate_radps)
    #: -> v = 0 (sigma zupt_sigma_mps) and b_g = mean gyro rate (sigma gyro_noise/sqrt(T));
    #: 0 disables
    zupt_speed_mps: float = 0.0
    zupt_sigma_mps: float = 0.005
    zupt_max_rate_radps: float = 0.005
    outage_after_s: float = 1.5            # no fix for this long = outage
    max_imu_gap_s: float = 0.5
    max_measurement_delay_s: float = 1.0
    max_pending_s: float = 5.0             # measurements waiting for IMU beyond this: dropped
    history_s: float = 120.0               # online trajectory buffer
    store_for_smoothing: bool = False

    def __post_init__(self) -> None:
        for name in ("gravity_mps2", "accel_noise", "gyro_noise", "init_velocity_sigma",
                     "init_roll_pitch_sigma_deg", "init_yaw_sigma_deg", "alignment_s",
                     "heading_init_distance_m", "fix_vertical_factor", "fix_min_sigma_m",
                     "gnss_velocity_sigma_mps", "odom_sigma_mps", "outage_after_s",
                     "max_imu_gap_s", "history_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"fusion.{name} must be > 0")
        for name in ("accel_bias_rw", "gyro_bias_rw", "init_accel_bias_sigma",
                     "init_gyro_bias_sigma", "fix_gate_chi2", "nonholonomic_sigma_mps",
                     "max_measurement_delay_s", "max_pending_s", "heading_init_min_speed_mps",
                     "zupt_speed_mps", "zupt_sigma_mps", "zupt_max_rate_radps"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"fusion.{name} must be >= 0")
        if not self.gnss_error_tau_s >= 0:
            raise ValueError("fusion.gnss_error_tau_s must be >= 0")
        if not 0.0 < self.gnss_error_correlated_fraction < 1.0:
            raise ValueError("fusion.gnss_error_correlated_fraction must be within (0, 1)")
        if self.odometry_mode not in ("always", "outage", "never"):
            raise ValueError("fusion.odometry_mode must be always | outage | never")
        if len(self.imu_rotation_rpy_deg) != 3:
            raise ValueError("fusion.imu_rotation_rpy_deg needs 3 values")
        if len(self.fix_sigma_unknown_m) != 3 or min(self.fix_sigma_unknown_m) <= 0:
            raise ValueError("fusion.fix_sigma_unknown_m needs 3 positive values")


@dataclass(frozen=True)
class Rejection:
    """Why an input was not used: a snake_case ``reason`` and a human ``detail``."""

    reason: str
    detail: str


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of the rotation vector ``w`` (scalar fast path)."""
    w0, w1, w2 = wf = w.tolist()  # Python floats: the scalar arithmetic is faster
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    K = _skew(wf)
    if th2 < 1e-16:
        return _I3 + K + 0.5 * (K @ K)
    th = math.sqrt(th2)
    return _I3 + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / th2) * (K @ K)


_IX_CACHE: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}


def _ix(rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """``np.ix_(rows, rows)``, made once per set of rows (the updates use three sets)."""
    key = tuple(rows)
    ix = _IX_CACHE.get(key)
    if ix is None:
        ix = _IX_CACHE[key] = np.ix_(rows, rows)
    return ix


def _yaw_of(R: np.ndarray) -> float:
    """Heading of the body x axis in the map (ENU: 0 = east, counter-clockwise)."""
    return math.atan2(R[1, 0], R[0, 0])


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt


@dataclass
class NavTrajectory:
    """A navigation solution sampled at epochs: the filter's history or the smoothed one.

    ``stamps_ns`` (N,), ``positions`` (N, 3) map, ``velocities`` (N, 3), ``R_map_base``
    (N, 3, 3), ``sigmas`` (N, 6): 1-sigma of east, north, up [m] and of the attitude
    error about east, north, up [rad]; ``cov_pose`` (N, 6, 6) optional full pose covariance
    (position, attitude).
    """

    stamps_ns: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    R_map_base: np.ndarray
    sigmas: np.ndarray
    cov_pose: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def pose_trajectory(self) -> PoseTrajectory:
        """The shared interpolator (:class:`se3.PoseTrajectory`) over these epochs."""
        stamps, idx = np.unique(self.stamps_ns, return_index=True)
        return PoseTrajectory(stamps, Rotation.from_matrix(self.R_map_base[idx]),
                              self.positions[idx])

    def slice_ns(self, start_ns: int, end_ns: int, margin: int = 2) -> NavTrajectory:
        """Epochs covering ``[start_ns, end_ns]`` (plus ``margin`` epochs each side)."""
        i0 = max(int(np.searchsorted(self.stamps_ns, start_ns, side="right")) - margin, 0)
        i1 = min(int(np.searchsorted(self.stamps_ns, end_ns, side="left")) + margin,
                 len(self.stamps_ns))
        s = slice(i0, i1)
        return NavTrajectory(self.stamps_ns[s], self.positions[s], self.velocities[s],
                             self.R_map_base[s], self.sigmas[s],
                             None if self.cov_pose is None else self.cov_pose[s])

    def rpy_deg(self) -> np.ndarray:
        """Roll, pitch, yaw (deg) of ``R_map_base`` (intrinsic ZYX, for reports only)."""
        return Rotation.from_matrix(self.R_map_base).as_euler("ZYX", degrees=True)[:, ::-1]


class _History:
    """Growable arrays of the filtered nominal state (online trajectory buffer).

    ``lazy_cov``: keep each epoch's error covariance ``P`` itself (a reference: the filter
    replaces P, never changes a recorded one in place, see :meth:`GnssInsFusion._record`)
    and take the pose blocks only when :meth:`view` needs them (the smoother's store keeps
    every P anyway, so this costs no memory and saves an indexing per epoch)."""

    def __init__(self, capacity: int = 4096, lazy_cov: bool = False) -> None:
        self.lazy_cov = lazy_cov
        self.Ps: list[np.ndarray] = []
        self.n = 0
        self.start = 0
        self.t = np.zeros(capacity, np.int64)
        self.p = np.zeros((capacity, 3))
        self.v = np.zeros((capacity, 3))
        self.R = np.zeros((capacity, 3, 3))
        self.cov = np.zeros((0 if lazy_cov else capacity, 6, 6))

    def _grow(self) -> None:
        live = self.n - self.start
        cap = max(2 * live, 4096)
        for name in ("t", "p", "v", "R") + (() if self.lazy_cov else ("cov",)):
            arr = getattr(self, name)
            new = np.zeros((cap,) + arr.shape[1:], arr.dtype)
            new[:live] = arr[self.start:self.n]
            setattr(self, name, new)
        self.n = live
        self.start = 0

    def append(self, t: int, p, v, R, P: np.ndarray) -> None:
        if self.n >= len(self.t):
            self._grow()
        i = self.n
        if i > self.start and self.t[i - 1] == t:
            i -= 1  # same epoch (update at an IMU time): overwrite
        else:
            self.n += 1
        self.t[i] = t
        self.p[i] = p
        self.v[i] = v
        self.R[i] = R
        if self.lazy_cov:
            Ps = self.Ps
            if i == len(Ps):
                Ps.append(P)
            else:
                Ps[i] = P
        else:
            self.cov[i] = P[_POSE_IX]

    def trim_before(self, t_ns: int) -> None:
        if self.lazy_cov:
            return  # the smoother's run: never trimmed
        k = int(np.searchsorted(self.t[self.start:self.n], t_ns)) - 1
        if k > 0:
            self.start += k

    def view(self) -> NavTrajectory:
        s = slice(self.start, self.n)
        if self.lazy_cov:
            Ps = self.Ps[self.start:self.n]
            cov = np.asarray(Ps)[(slice(None),) + _POSE_IX] if Ps else np.zeros((0, 6, 6))
        else:
            cov = self.cov[s].copy()
        sig = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
        return NavTrajectory(self.t[s].copy(), self.p[s].copy(), self.v[s].copy(),
                             self.R[s].copy(), sig, cov)

    def at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (position, R) at ``t_ns`` (nearest-epoch rotation; for late fixes)."""
        ts = self.t[self.start:self.n]
        j = int(np.searchsorted(ts, t_ns))
        j = min(max(j, 1), len(ts) - 1)
        t0, t1 = ts[j - 1], ts[j]
        w = 0.0 if t1 == t0 else float(np.clip((t_ns - t0) / (t1 - t0), 0.0, 1.0))
        p = self.p[self.start + j - 1] * (1 - w) + self.p[self.start + j] * w
        R = self.R[self.start + j - 1] if w < 0.5 else self.R[self.start + j]
        v = self.v[self.start + j - 1] * (1 - w) + self.v[self.start + j] * w
        return p, R, v


@dataclass
class _Meas:
    stamp_ns: int
    kind: str  # "fix" | "vel" | "odom" | "zupt"
    z: np.ndarray
    cov: np.ndarray
    lever: np.ndarray
    extra: dict = field(default_factory=dict)
    deferred: bool = False  # waiting for IMU: its outcome goes to GnssInsFusion.resolved


class GnssInsFusion:
    """Event-driven GNSS/INS fusion with initialisation, outages and optional smoothing.

    Feed IMU samples with :meth:`add_imu` (strictly increasing stamps) and measurements
    with :meth:`add_fix` / :meth:`add_velocity` / :meth:`add_odometry` in any order within
    ``max_measurement_delay_s``. Each returns ``None`` when accepted (used, buffered or
    pending) or a :class:`Rejection`. Query :meth:`trajectory` for the filtered history,
    :meth:`smooth` (with ``store_for_smoothing``) for the RTS-smoothed one.
    """

    def __init__(self, config: FusionConfig | None = None,
                 gnss_lever_arm_m: np.ndarray | None = None, odom_scale: float = 1.0) -> None:
        self.cfg = config or FusionConfig()
        if not odom_scale > 0:
            raise ValueError("odom_scale must be > 0")
        self.odom_scale = float(odom_scale)
        self.gnss_lever_arm_m = (np.zeros(3) if gnss_lever_arm_m is None
                                 else np.asarray(gnss_lever_arm_m, float).reshape(3))
        self.R_base_imu = Rotation.from_euler("xyz", self.cfg.imu_rotation_rpy_deg,
                                              degrees=True).as_matrix()
        self.g = np.array([0.0, 0.0, -self.cfg.gravity_mps2])
        self.initialised = False
        self.kf: KalmanFilter | None = None
        self.gm = self.cfg.gnss_error_tau_s > 0
        self.nx = 18 if self.gm else NX
        self.gb = np.zeros(3)              # GNSS error estimate (map frame, m)
        self._gb_var = np.zeros(3)         # its stationary variance (from the fixes)
        # nominal state
        self.t_ns: int | None = None
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.ba = np.zeros(3)
        self.bg = np.zeros(3)
        self._last_imu: tuple[int, np.ndarray, np.ndarray] | None = None
        self._pending: list[_Meas] = []
        self._pre_imu: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._pre_meas: list[_Meas] = []
        self._hist = _History(lazy_cov=self.cfg.store_for_smoothing)
        self._store: dict[str, list] | None = None
        self.last_fix_ns: int | None = None
        self.first_fix_ns: int | None = None
        self.in_outage = False
        self.outages: list[list[int]] = []  # [start_ns, end_ns] of detected outages
        self.rejoin_jumps: list[dict] = []
        self.stats: dict[str, int] = {"imu": 0, "fix": 0, "vel": 0, "odom": 0, "imu_gap": 0,
                                      "fix_covariance_defaulted": 0, "fix_2d": 0, "zupt": 0}
        # gyro integral since the last odometry update (zero-angular-rate update): sum of
        # w_m dt (rad, base frame) and of dt (s)
        self._gyro_sum = np.zeros(3)
        self._gyro_t = 0.0
        self._F = np.eye(self.nx)
        self._q_key: object = None         # _Q of the last IMU interval, reused
        self._q_last: np.ndarray | None = None
        self.init_info: dict = {}
        self._gated_in_row = 0
        self.gate_resets_ns: list[int] = []
        #: True when the last add_fix/add_velocity/add_odometry was queued for a later IMU
        #: sample; its outcome then appears in ``resolved`` as (kind, Rejection | None)
        self.last_submit_pending = False
        self.resolved: list[tuple[str, Rejection | None]] = []
        self.last_fix_residual: np.ndarray | None = None
        #: ENU covariance of the last accepted fix (3x3): GNSS errors are correlated in
        #: time, so averaging fixes cannot make the position better known than one fix
        self.last_fix_cov: np.ndarray | None = None
        #: (stamp_ns, east, north, up) innovation of every applied fix (pre-update residual)
        self.fix_residuals: list[tuple[int, float, float, float]] = []

    # ------------------------------------------------------------------ inputs
    def add_imu(self, stamp_ns: int, accel: np.ndarray, gyro: np.ndarray) -> Rejection | None:
        """Add one IMU sample (specific force m/s^2, angular rate rad/s, in the IMU frame)."""
        a = np.asarray(accel, float).reshape(3)
        w = np.asarray(gyro, float).reshape(3)
        if not (np.isfinite(a).all() and np.isfinite(w).all()):
            return Rejection("non_finite", f"IMU sample at {stamp_ns} has NaN/inf")
        last = self._last_imu[0] if self._last_imu is not None else (
            self._pre_imu[-1][0] if self._pre_imu else None)
        if last is not None and stamp_ns <= last:
            reason = "duplicate_stamp" if stamp_ns == last else "time_backwards"
            return Rejection(reason, f"IMU stamp {stamp_ns} <= previous {last} "
                             f"({(stamp_ns - last) * 1e-9:+.4f} s)")
        a = self.R_base_imu @ a
        w = self.R_base_imu @ w
        self.stats["imu"] += 1
        if not self.initialised:
            self._pre_imu.append((int(stamp_ns), a, w))
            horizon = stamp_ns - int(max(self.cfg.history_s, 10.0) * 1e9)
            if self._pre_imu[0][0] < horizon:
                self._pre_imu = [s for s in self._pre_imu if s[0] >= horizon]
            self._try_initialise()
            return None
        self._process_imu(int(stamp_ns), a, w)
        return None

    def add_fix(self, stamp_ns: int, position_map: np.ndarray, cov: np.ndarray | None,
                status: int = STATUS_FIX, covariance_type: int = 2,
                lever_arm_m: np.ndarray | None = None) -> Rejection | None:
        """Add a GNSS fix already converted to the map frame (antenna position).

        ``cov`` the 3x3 ENU position covariance (NavSatFix row-major 9 values accepted);
        ``covariance_type`` the NavSatFix COVARIANCE_TYPE_* (0 unknown -> status default).
        A NaN height gives a horizontal-only update.
        """
        z = np.asarray(position_map, float).reshape(3)
        if status is None or int(status) < STATUS_FIX:
            return Rejection("no_fix", f"NavSatFix status {status} (NO_FIX)")
        if not np.all(np.isfinite(z[:2])):
            return Rejection("non_finite", "NavSatFix latitude/longitude is NaN")
        C = self._fix_covariance(cov, int(status), int(covariance_type))
        if C is None:
            return Rejection("bad_covariance", "position covariance is not positive")
        lever = self.gnss_lever_arm_m if lever_arm_m is None else np.asarray(lever_arm_m,
                                                                             float)
        m = _Meas(int(stamp_ns), "fix", z, C, lever, {"status": int(status)})
        return self._submit(m)

    def add_velocity(self, stamp_ns: int, velocity_map: np.ndarray,
                     cov: np.ndarray | None = None) -> Rejection | None:
        """Add a GNSS velocity (antenna, map frame ENU, m/s)."""
        z = np.asarray(velocity_map, float).reshape(3)
        if not np.all(np.isfinite(z)):
            return Rejection("non_finite", "GNSS velocity has NaN/inf")
        C = self._cov_or_default(cov, self.cfg.gnss_velocity_sigma_mps, 3)
        return self._submit(_Meas(int(stamp_ns), "vel", z, C, self.gnss_lever_arm_m))

    def add_odometry(self, stamp_ns: int, forward_speed_mps: float,
                     variance: float | None = None) -> Rejection | None:
        """Add a wheel-odometry forward speed (body x); adds the non-holonomic constraint."""
        s = float(forward_speed_mps)
        if not math.isfinite(s):
            return Rejection("non_finite", "odometry speed is NaN/inf")
        var = variance if (variance is not None and math.isfinite(variance)
                           and variance > 0) else self.cfg.odom_sigma_mps ** 2
        nh = self.cfg.nonholonomic_sigma_mps
        if self.cfg.odometry_mode == "never" and nh <= 0:
            return Rejection("odometry_disabled", "fusion.odometry_mode is off")
        if self.cfg.zupt_speed_mps > 0 and abs(s) <= self.cfg.zupt_speed_mps:
            zs = self.cfg.zupt_sigma_mps
            return self._submit(_Meas(int(stamp_ns), "zupt", np.zeros(3), np.eye(3) * zs * zs,
                                      np.zeros(3)))
        z = np.array([s * self.odom_scale, 0.0, 0.0])
        C = np.diag([var, nh * nh, nh * nh])
        return self._submit(_Meas(int(stamp_ns), "odom", z, C, np.zeros(3)))

    # ---------------------------------------------------------------- queries
    @property
    def covariance(self) -> np.ndarray:
        """Current 15x15 error-state covariance (zeros before initialisation)."""
        return np.zeros((self.nx, self.nx)) if self.kf is None else self.kf.P.copy()

    def outage_age_s(self, now_ns: int | None = None) -> float:
        """Seconds since the last accepted fix (inf if none yet)."""
        now = self.t_ns if now_ns is None else now_ns
        if self.last_fix_ns is None or now is None:
            return math.inf
        return max(0.0, (now - self.last_fix_ns) * 1e-9)

    def trajectory(self) -> NavTrajectory:
        """The filtered history (the online trajectory buffer)."""
        return self._hist.view()

    @property
    def start_ns(self) -> int | None:
        return int(self._hist.t[self._hist.start]) if self._hist.n > self._hist.start else None

    # ---------------------------------------------------------------- internals
    def _cov_or_default(self, cov, sigma: float, n: int) -> np.ndarray:
        if cov is not None:
            C = np.asarray(cov, float).reshape(n, n)
            if np.all(np.isfinite(C)) and np.all(np.diag(C) > 0):
                return 0.5 * (C + C.T)
        return np.eye(n) * sigma * sigma

    def _fix_covariance(self, cov, status: int, ctype: int) -> np.ndarray | None:
        C = None
        if cov is not None and ctype > 0:
            C = np.asarray(cov, float).reshape(3, 3)
            C = 0.5 * (C + C.T)
            if not np.all(np.isfinite(C)) or np.any(np.diag(C) <= 0):
                C = None
            else:
                try:
                    np.linalg.cholesky(C)
                except np.linalg.LinAlgError:
                    C = np.diag(np.diag(C))
        if C is None:
            self.stats["fix_covariance_defaulted"] += 1
            s = self.cfg.fix_sigma_unknown_m[min(max(status, 0), 2)]
            C = np.diag([s * s, s * s, (s * self.cfg.fix_vertical_factor) ** 2])
        floor = self.cfg.fix_min_sigma_m ** 2
        C = C + np.diag(np.maximum(floor - np.diag(C), 0.0))
        return C

    def _submit(self, m: _Meas) -> Rejection | None:
        self.last_submit_pending = False
        if not self.initialised:
            self._pre_meas.append(m)
            horizon = m.stamp_ns - int(max(self.cfg.history_s, 10.0) * 1e9)
            if self._pre_meas[0].stamp_ns < horizon:
                self._pre_meas = [x for x in self._pre_meas if x.stamp_ns >= horizon]
            if not self._pre_imu and m.kind == "fix":
                first = min(x.stamp_ns for x in self._pre_meas)
                if (m.stamp_ns - first) * 1e-9 > self.cfg.max_pending_s:
                    self._pre_meas = [x for x in self._pre_meas
                                      if (m.stamp_ns - x.stamp_ns) * 1e-9
                                      <= self.cfg.max_pending_s]
                    return Rejection("no_imu", "no IMU data: cannot initialise the INS")
            self._try_initialise()
            return None
        now = self.t_ns
        if m.stamp_ns > now:
            if (m.stamp_ns - now) * 1e-9 > self.cfg.max_pending_s:
                return Rejection("no_imu", f"IMU silent for {(m.stamp_ns - now) * 1e-9:.1f} s "
                                 f"(> {self.cfg.max_pending_s} s): {m.kind} dropped")
            m.deferred = True
            self.last_submit_pending = True
            self._pending.append(m)
            self._pending.sort(key=lambda x: x.stamp_ns)
            return None
        delay = (now - m.stamp_ns) * 1e-9
        if delay > self.cfg.max_measurement_delay_s:
            return Rejection("too_old", f"{m.kind} {delay:.3f} s older than the filter time")
        return self._apply(m, late=delay > 0)

    # -- initialisation
    def _try_initialise(self) -> None:
        if not self._pre_imu:
            return
        fixes = sorted((m for m in self._pre_meas if m.kind == "fix"),
                       key=lambda m: m.stamp_ns)
        if not fixes:
            return
        f0 = fixes[0]
        # the newest IMU stamp decides the early returns below (the stamps' array, O(n) per
        # sample while waiting, only once they pass)
        last_imu_ns = self._pre_imu[-1][0]
        if last_imu_ns < f0.stamp_ns:
            return
        cfg = self.cfg
        yaw_src = None
        yaw_at_ns = None
        yaw = math.nan
        if math.isfinite(cfg.initial_yaw_deg):
            yaw, yaw_at_ns, yaw_src = math.radians(cfg.initial_yaw_deg), f0.stamp_ns, "config"
        yaw_sigma = math.radians(cfg.init_yaw_sigma_deg)
        if yaw_src is None:
            for m in sorted((m for m in self._pre_meas if m.kind == "vel"),
                            key=lambda m: m.stamp_ns):
                speed = math.hypot(m.z[0], m.z[1])
                sig_v = math.sqrt(max(0.5 * (m.cov[0, 0] + m.cov[1, 1]), 0.0))
                if m.stamp_ns >= f0.stamp_ns and speed >= max(cfg.heading_init_min_speed_mps,
                                                              10.0 * sig_v, 1e-3):
                    yaw, yaw_at_ns, yaw_src = math.atan2(m.z[1], m.z[0]), m.stamp_ns, \
                        "gnss_velocity"
                    yaw_sigma = math.hypot(yaw_sigma, sig_v / speed)
                    break
        if yaw_src is None:
            for m in fixes[1:]:
                d = m.z[:2] - f0.z[:2]
                dist = math.hypot(d[0], d[1])
                # the chord must be long against the fix noise: sigma_yaw ~ sigma_h / d
                sig_h = math.sqrt(0.5 * (f0.cov[0, 0] + f0.cov[1, 1] + m.cov[0, 0]
                                         + m.cov[1, 1]))
                if dist >= max(cfg.heading_init_distance_m, 10.0 * sig_h):
                    yaw = math.atan2(d[1], d[0])
                    yaw_at_ns = (f0.stamp_ns + m.stamp_ns) // 2
                    yaw_src = "gnss_track"
                    yaw_sigma = math.hypot(yaw_sigma, sig_h / dist)
                    break
        if yaw_src is None or last_imu_ns < yaw_at_ns:
            return
        if last_imu_ns < f0.stamp_ns + int(cfg.alignment_s * 0.5e9):
            return  # the alignment window is not complete yet
        imu_t = np.array([s[0] for s in self._pre_imu], np.int64)
        # start at the first IMU sample at/after the first fix
        k0 = int(np.searchsorted(imu_t, f0.stamp_ns))
        t0 = int(imu_t[k0])
        # static alignment: mean specific force around the start
        win = (imu_t >= t0 - int(cfg.alignment_s * 1e9 / 2)) & \
              (imu_t <= t0 + int(cfg.alignment_s * 1e9 / 2))
        sel = np.flatnonzero(win)
        acc = np.mean([self._pre_imu[i][1] for i in sel], axis=0)
        w_mean = np.mean([self._pre_imu[i][2] for i in sel], axis=0)
        gyr = float(np.linalg.norm(w_mean))
        speed0 = 0.0
        if len(fixes) >= 2 and fixes[1].stamp_ns > f0.stamp_ns:
            d01 = fixes[1].z[:2] - f0.z[:2]
            speed0 = math.hypot(d01[0], d01[1]) / ((fixes[1].stamp_ns - f0.stamp_ns) * 1e-9)
        # remove the centripetal part w x v (body forward speed) of a turning start
        acc = acc - np.cross(w_mean, [speed0, 0.0, 0.0])
        roll = math.atan2(acc[1], acc[2])
        pitch = math.atan2(-acc[0], math.hypot(acc[1], acc[2]))
        rp_sigma = math.radians(cfg.init_roll_pitch_sigma_deg)
        if abs(float(np.linalg.norm(acc)) - cfg.gravity_mps2) > 0.2 or gyr > 0.05:
            # not static, not straight: the mean specific force is not gravity alone; take
            # the level attitude it gives but trust it much less
            rp_sigma = max(rp_sigma, math.radians(5.0))
            log.warning("alignment window is not static (|f| %.2f m/s^2, |w| %.3f rad/s): "
                        "roll/pitch initial sigma %.1f deg", float(np.linalg.norm(acc)), gyr,
                        math.degrees(rp_sigma))
        R_lvl = Rotation.from_euler("ZYX", [0.0, pitch, roll]).as_matrix()
        # integrate the gyro from t0 to the heading time, with zero initial yaw
        R = R_lvl.copy()
        for i in range(k0, len(self._pre_imu) - 1):
            if imu_t[i] >= yaw_at_ns:
                break
            dt = (imu_t[i + 1] - imu_t[i]) * 1e-9
            w = 0.5 * (self._pre_imu[i][2] + self._pre_imu[i + 1][2])
            R = R @ _exp_so3(w * dt)
        dpsi = _yaw_of(R) - _yaw_of(R_lvl)
        yaw0 = yaw - dpsi
        R0 = Rotation.from_euler("ZYX", [yaw0, pitch, roll]).as_matrix()
        # velocity: GNSS velocity near t0, else first two fixes, else zero
        v0 = np.zeros(3)
        vels = [m for m in self._pre_meas if m.kind == "vel"
                and abs(m.stamp_ns - t0) < 0.5e9]
        if vels:
            v0 = min(vels, key=lambda m: abs(m.stamp_ns - t0)).z.copy()
        elif len(fixes) >= 2 and fixes[1].stamp_ns > f0.stamp_ns:
            v0 = (fixes[1].z - f0.z) / ((fixes[1].stamp_ns - f0.stamp_ns) * 1e-9)
            if not np.isfinite(v0[2]):
                v0[2] = 0.0
        p0 = f0.z - R0 @ f0.lever + v0 * ((t0 - f0.stamp_ns) * 1e-9)
        if not np.isfinite(p0[2]):
            p0[2] = 0.0
        self.p, self.v, self.R = p0, v0, R0
        self.ba = np.zeros(3)
        self.bg = np.zeros(3)
        self.t_ns = t0
        kf = KalmanFilter(dim_x=self.nx, dim_z=3)
        kf.x = np.zeros((self.nx, 1))
        P = np.zeros((self.nx, self.nx))
        P[_P, _P] = f0.cov + np.eye(3) * 1e-4
        if self.gm:
            # p0 = z0 - R l: its error is -(GNSS error) - white, correlated with the GM state
            self._gb_var = cfg.gnss_error_correlated_fraction * np.diag(f0.cov).copy()
            if not np.isfinite(f0.z[2]):
                self._gb_var[2] = 1e-8
            P[_GB, _GB] = np.diag(self._gb_var)
            P[_P, _GB] = P[_GB, _P] = -np.diag(self._gb_var)
        if not np.isfinite(f0.z[2]):
            P[2, 2] = 100.0
        vs = cfg.init_velocity_sigma
        P[_V, _V] = np.eye(3) * vs * vs
        rp = rp_sigma
        ys = yaw_sigma
        P[_TH, _TH] = np.diag([rp * rp, rp * rp, ys * ys])
        P[_BA, _BA] = np.eye(3) * cfg.init_accel_bias_sigma ** 2
        P[_BG, _BG] = np.eye(3) * cfg.init_gyro_bias_sigma ** 2
        kf.P = P
        self.kf = kf
        self.initialised = True
        self.init_info = {"t0_ns": t0, "yaw_source": yaw_src,
                          "yaw_sigma_deg": math.degrees(yaw_sigma),
                          "yaw_deg": math.degrees(yaw0), "roll_deg": math.degrees(roll),
                          "pitch_deg": math.degrees(pitch)}
        log.info("GNSS/INS initialised at %d: yaw %.2f deg from %s, roll %.2f pitch %.2f",
                 t0, math.degrees(yaw0), yaw_src, math.degrees(roll), math.degrees(pitch))
        if cfg.store_for_smoothing:
            self._store = {k: [] for k in ("t", "p", "v", "R", "ba", "bg", "P", "Fb", "dt",
                                           "delta", "Qx", "gbv")}
        self._last_imu = (t0, self._pre_imu[k0][1], self._pre_imu[k0][2])
        self._record(first=True)
        pre_imu = self._pre_imu[k0 + 1:]
        pre_meas = sorted((m for m in self._pre_meas if m.stamp_ns >= t0),
                          key=lambda m: m.stamp_ns)
        self._pre_imu, self._pre_meas = [], []
        # the first fix initialised the position: it is used
        self.last_fix_ns = f0.stamp_ns
        self.first_fix_ns = f0.stamp_ns
        self.stats["fix"] += 1
        self._pending = [m for m in pre_meas if m is not f0]
        for t, a, w in pre_imu:
            self._process_imu(t, a, w)

    # -- propagation
    def _process_imu(self, t: int, a: np.ndarray, w: np.ndarray) -> None:
        t_prev, a_prev, w_prev = self._last_imu
        dt_all = (t - t_prev) * 1e-9
        if dt_all > self.cfg.max_imu_gap_s:
            self.stats["imu_gap"] += 1
            log.warning("IMU gap of %.3f s before %d: propagating on the last sample", dt_all, t)
            a_m, w_m = a_prev, w_prev
        else:
            a_m, w_m = 0.5 * (a + a_prev), 0.5 * (w + w_prev)
        self._gyro_sum += w_m * dt_all
        self._gyro_t += dt_all
        while self._pending and self._pending[0].stamp_ns <= t:
            m = self._pending.pop(0)
            self._propagate(m.stamp_ns, a_m, w_m)
            r = self._apply(m, late=False)
            if m.deferred:
                self.resolved.append((m.kind, r))
        self._propagate(t, a_m, w_m)
        self._last_imu = (t, a, w)
        self._check_outage()
        if self._hist.n - self._hist.start > 8192 and not self.cfg.store_for_smoothing:
            self._hist.trim_before(t - int(self.cfg.history_s * 1e9))

    def _propagate(self, t: int, a_m: np.ndarray, w_m: np.ndarray) -> None:
        dt = (t - self.t_ns) * 1e-9
        if dt <= 0:
            return
        w = w_m - self.bg
        a = a_m - self.ba
        dR_half = _exp_so3(w * (0.5 * dt))
        dR = dR_half @ dR_half          # Exp(w dt) = Exp(w dt / 2)^2
        R_mid = self.R @ dR_half
        Ra = R_mid @ a
        acc = Ra + self.g
        self.p = self.p + self.v * dt + 0.5 * dt * dt * acc
        self.v = self.v + acc * dt
        self.R = self.R @ dR
        # error-state transition
        S = _skew(Ra)
        # one F for every step: the blocks below are rewritten in place, the rest stays
        # identity (the same products as -0.5 dt^2 S, -S dt, -R_mid dt, ...: negating a
        # factor is exact, so these are the same bits)
        F = self._F
        F[0, 3] = F[1, 4] = F[2, 5] = dt  # _I3 * dt: its zeros stay zeros
        c2 = -0.5 * dt * dt
        F[_P, _TH] = S * c2
        F[_V, _TH] = S * -dt
        F[_V, _BA] = F[_TH, _BG] = R_mid * -dt
        F[_P, _BA] = R_mid * c2
        if self.gm:
            phi = math.exp(-dt / self.cfg.gnss_error_tau_s)
            F[_GB, _GB] = _I3 * phi
            self.gb = self.gb * phi            # the nominal error decays like the process
        kf = self.kf
        kf.F = F
        # the IMU interval is nearly always the same: reuse Q for an unchanged dt (and GNSS
        # error variance)
        key = (dt, self._gb_var.tobytes()) if self.gm else dt
        if key != self._q_key:
            self._q_key, self._q_last = key, self._Q(dt)
        kf.Q = self._q_last
        kf.predict()
        self.t_ns = t
        self._record(Fb=(S, R_mid, dt))

    def _Q(self, dt: float, gb_var: np.ndarray | None = None) -> np.ndarray:
        c = self.cfg
        qa = c.accel_noise ** 2 * dt
        qg = c.gyro_noise ** 2 * dt
        q = np.zeros(self.nx)
        q[0:3] = qa * dt * dt / 3.0
        q[3:6] = qa
        q[6:9] = qg
        q[9:12] = c.accel_bias_rw ** 2 * dt
        q[12:15] = c.gyro_bias_rw ** 2 * dt
        if self.gm:
            var = self._gb_var if gb_var is None else gb_var
            q[15:18] = var * (1.0 - math.exp(-2.0 * dt / c.gnss_error_tau_s))
        Q = np.diag(q)
        Q[_P, _V] = Q[_V, _P] = _I3 * (qa * dt / 2.0)
        return Q

    def _Q_batch(self, dt: np.ndarray, gb_var: np.ndarray) -> np.ndarray:
        """:meth:`_Q` for every epoch at once (n, nx, nx); zero where ``dt <= 0``."""
        c = self.cfg
        n = len(dt)
        pos = dt > 0
        d = np.where(pos, dt, 0.0)
        qa = c.accel_noise ** 2 * d
        qg = c.gyro_noise ** 2 * d
        Q = np.zeros((n, self.nx, self.nx))
        i3 = np.arange(3)
        Q[:, i3, i3] = (qa * d * d / 3.0)[:, None]
        Q[:, 3 + i3, 3 + i3] = qa[:, None]
        Q[:, 6 + i3, 6 + i3] = qg[:, None]
        Q[:, 9 + i3, 9 + i3] = (c.accel_bias_rw ** 2 * d)[:, None]
        Q[:, 12 + i3, 12 + i3] = (c.gyro_bias_rw ** 2 * d)[:, None]
        if self.gm:
            decay = 1.0 - np.exp(-2.0 * d / c.gnss_error_tau_s)
            Q[:, 15 + i3, 15 + i3] = gb_var * decay[:, None]
        off = qa * d / 2.0
        Q[:, i3, 3 + i3] = off[:, None]
        Q[:, 3 + i3, i3] = off[:, None]
        return Q

    def _record(self, first: bool = False, Fb=None) -> None:
        P = self.kf.P
        if first:
            P = P.copy()
        self._hist.append(self.t_ns, self.p, self.v, self.R, P)
        if self._store is not None:
            # the nominal state's arrays and P are replaced, never changed in place (each
            # step and update assigns new ones; the one in-place change of P, a gate
            # reset, is followed by the update whose posterior replaces the stored P):
            # kept without copies. delta / Qx: None for zero (most epochs)
            s = self._store
            s["t"].append(self.t_ns)
            s["p"].append(self.p)
            s["v"].append(self.v)
            s["R"].append(self.R)
            s["ba"].append(self.ba)
            s["bg"].append(self.bg)
            s["P"].append(P)
            if Fb is None:
                s["Fb"].append((np.zeros((3, 3)), np.eye(3), 0.0))
            else:
                s["Fb"].append(Fb)
            s["delta"].append(None)
            s["Qx"].append(None)
            s["gbv"].append(self._gb_var.copy() if self.gm else self._gb_var)

    def _check_outage(self) -> None:
        age = self.outage_age_s()
        if not self.in_outage and age > self.cfg.outage_after_s:
            self.in_outage = True
            self.outages.append([int(self.last_fix_ns), -1])
            log.warning("GNSS outage: no fix for %.1f s, dead reckoning", age)

    # -- updates
    def _apply(self, m: _Meas, late: bool) -> Rejection | None:
        if late:
            p_then, R_then, v_then = self._hist.at(m.stamp_ns)
        else:
            p_then, R_then, v_then = self.p, self.R, self.v
        R = self.R
        if m.kind == "fix":
            Rl = R @ m.lever
            h = p_then + R_then @ m.lever
            rows = [0, 1, 2] if np.isfinite(m.z[2]) else [0, 1]
            H = np.zeros((3, self.nx))
            H[:, _P] = _I3
            H[:, _TH] = -_skew(Rl)
            cov = m.cov
            if self.gm:
                # z = p + R l + b + white: the GM state b carries the correlated part
                f = self.cfg.gnss_error_correlated_fraction
                H[:, _GB] = _I3
                h = h + self.gb
                self._gb_var = f * np.diag(m.cov).copy()
                if not np.isfinite(m.z[2]):
                    self._gb_var[2] = 1e-8
                cov = (1.0 - f) * m.cov + np.eye(3) * self.cfg.fix_min_sigma_m ** 2
            y = (m.z - h)
            if len(rows) == 2:
                self.stats["fix_2d"] += 1
            H, y, C = H[rows], y[rows], cov[_ix(rows)]
        elif m.kind == "vel":
            w = (self._last_imu[2] - self.bg) if self._last_imu is not None else np.zeros(3)
            r = R @ np.cross(w, m.lever)
            H = np.zeros((3, self.nx))
            H[:, _V] = _I3
            H[:, _TH] = -_skew(r)
            y = m.z - (v_then + r)
            C = m.cov
        elif m.kind == "zupt":
            # stationary (odometry speed ~ 0): v = 0 and, when the IMU was still over the
            # interval since the last odometry, the mean gyro rate is the gyro bias (ZARU)
            w_mean = self._gyro_sum / self._gyro_t if self._gyro_t > 0 else None
            self._gyro_sum = np.zeros(3)
            T_w, self._gyro_t = self._gyro_t, 0.0
            if w_mean is None or float(np.linalg.norm(w_mean - self.bg)) > \
                    self.cfg.zupt_max_rate_radps:
                self.stats["zupt_not_still"] = self.stats.get("zupt_not_still", 0) + 1
                return None
            H = np.zeros((6, self.nx))
            H[0:3, _V] = _I3
            H[3:6, _BG] = _I3
            y = np.r_[-v_then, w_mean - self.bg]
            C = np.zeros((6, 6))
            C[0:3, 0:3] = m.cov
            C[3:6, 3:6] = _I3 * (self.cfg.gyro_noise ** 2 / T_w)
        else:  # odom: body-frame velocity (forward speed per mode, non-holonomic y/z)
            self._gyro_sum = np.zeros(3)
            self._gyro_t = 0.0
            Rt = R.T
            H = np.zeros((3, self.nx))
            H[:, _V] = Rt
            H[:, _TH] = Rt @ _skew(self.v)
            y = m.z - R_then.T @ v_then
            mode = self.cfg.odometry_mode
            rows = [0] if mode == "always" or (mode == "outage" and self.in_outage) else []
            if self.cfg.nonholonomic_sigma_mps > 0:
                rows += [1, 2]
            if not rows:
                self.stats["odom"] += 1
                return None
            H, y, C = H[rows], y[rows], m.cov[_ix(rows)]
        kf = self.kf
        S = H @ kf.P @ H.T + C
        try:
            d2 = float(y @ np.linalg.solve(S, y))
        except np.linalg.LinAlgError:
            return Rejection("singular_innovation", f"{m.kind} innovation covariance singular")
        gate = self.cfg.fix_gate_chi2
        if m.kind == "fix" and gate > 0 and d2 > gate * len(y) / 3.0:
            self._gated_in_row += 1
            if self._gated_in_row < 5:
                return Rejection("innovation_gate",
                                 f"fix residual {np.linalg.norm(y):.3f} m, chi2 {d2:.1f} > gate")
            # five fixes in a row disagree: the filter, not the receiver, is wrong. Accept
            # this one with its covariance inflated to the residual (logged, counted).
            self.stats["gate_resets"] = self.stats.get("gate_resets", 0) + 1
            log.warning("5 fixes in a row failed the innovation gate (residual %.2f m): "
                        "re-anchoring on GNSS", float(np.linalg.norm(y)))
            C = C + np.diag(y * y)
            extra = np.diag(np.r_[y * y, 0.0][:3]) if len(y) == 2 else np.diag(y * y)
            kf.P[_P, _P] += extra
            if self._store is not None:  # the smoother must know about the inflation
                qx = self._store["Qx"]
                if qx[-1] is None:
                    qx[-1] = np.zeros((self.nx, self.nx))
                qx[-1][_P, _P] += extra
            self.gate_resets_ns.append(int(m.stamp_ns))
        if m.kind == "fix":
            self._gated_in_row = 0
        kf.dim_z = len(y)
        kf.update(y.reshape(-1, 1), R=C, H=H)
        dx = kf.x[:, 0].copy()
        self._inject(dx)
        if m.kind == "fix":
            self.last_fix_residual = y
            Cf = np.zeros((3, 3))
            Cf[:len(y), :len(y)] = C
            self.last_fix_cov = Cf
            r3 = (m.z - h) if len(y) == 3 else np.array([y[0], y[1], np.nan])
            self.fix_residuals.append((int(m.stamp_ns), float(r3[0]), float(r3[1]),
                                       float(r3[2])))
            if self.in_outage:
                self.in_outage = False
                self.outages[-1][1] = int(m.stamp_ns)
                jump = float(np.linalg.norm(dx[_P]))
                self.rejoin_jumps.append({"stamp_ns": int(m.stamp_ns), "jump_m": jump,
                                          "outage_s": (m.stamp_ns - self.outages[-1][0]) * 1e-9})
                log.warning("GNSS back after %.1f s outage: position corrected by %.3f m",
                            self.rejoin_jumps[-1]["outage_s"], jump)
            self.last_fix_ns = max(int(m.stamp_ns), self.last_fix_ns or 0)
        self.stats[m.kind] += 1
        return None

    def _inject(self, dx: np.ndarray) -> None:
        self.p = self.p + dx[_P]
        self.v = self.v + dx[_V]
        self.R = _orthonormalise(_exp_so3(dx[_TH]) @ self.R)
        self.ba = self.ba + dx[_BA]
        self.bg = self.bg + dx[_BG]
        if self.gm:
            self.gb = self.gb + dx[_GB]
        self.kf.x[:] = 0.0
        self._hist.append(self.t_ns, self.p, self.v, self.R, self.kf.P)
        if self._store is not None:  # new arrays, as in _record: no copies
            s = self._store
            s["p"][-1] = self.p
            s["v"][-1] = self.v
            s["R"][-1] = self.R
            s["ba"][-1] = self.ba
            s["bg"][-1] = self.bg
            s["P"][-1] = self.kf.P
            d = s["delta"][-1]
            s["delta"][-1] = (np.zeros(self.nx) if d is None else d) + dx

    # ---------------------------------------------------------------- smoothing
    def smooth(self) -> NavTrajectory:
        """Rauch-Tung-Striebel smoothing of the whole stored run (``store_for_smoothing``).

        Backward pass over the epochs (k = N-2 .. 0), with ``P_k`` the posterior,
        ``F_{k+1}`` the transition k -> k+1, ``P-_{k+1} = F P_k F^T + Q``, ``d_{k+1}`` the
        correction injected at k+1 and ``e`` the smoothed error about the filtered nominal::

            C_k = P_k F^T (P-_{k+1})^-1,  e_k = C_k (e_{k+1} + d_{k+1}),
            Ps_k = P_k + C_k (Ps_{k+1} - P-_{k+1}) C_k^T
        """
        if self._store is None or not self._store["t"]:
            raise RuntimeError("smoothing needs store_for_smoothing=True and an initialised run")
        s = self._store
        t = np.asarray(s["t"], np.int64)
        n = len(t)
        P = np.asarray(s["P"])
        nx = self.nx
        delta = np.zeros((n, nx))
        for k, d in enumerate(s["delta"]):
            if d is not None:
                delta[k] = d
        Qx = np.zeros((n, nx, nx))
        for k, q in enumerate(s["Qx"]):
            if q is not None:
                Qx[k] = q
        # the per-epoch transition blocks and process noise, batched over the epochs (the
        # same entries as _propagate / _Q build one step at a time)
        S = np.array([fb[0] for fb in s["Fb"]])
        R_mid = np.array([fb[1] for fb in s["Fb"]])
        dt = np.array([fb[2] for fb in s["Fb"]], float)
        dt[0] = 0.0  # the first epoch has no transition into it
        dt3 = dt[:, None, None]
        Fs = np.repeat(np.eye(nx)[None], n, axis=0)
        Fs[:, _P, _V] = _I3 * dt3
        Fs[:, _P, _TH] = -0.5 * dt3 * dt3 * S
        Fs[:, _V, _TH] = -S * dt3
        Fs[:, _V, _BA] = -R_mid * dt3
        Fs[:, _P, _BA] = -0.5 * dt3 * dt3 * R_mid
        Fs[:, _TH, _BG] = -R_mid * dt3
        Qs = self._Q_batch(dt, np.asarray(s["gbv"]))
        if self.gm:
            Fs[:, _GB, _GB] = _I3 * np.exp(-dt / self.cfg.gnss_error_tau_s)[:, None, None]
        # batched: P-_{k+1} and the gains
        Fn = Fs[1:]
        Pprior = Fn @ P[:-1] @ np.swapaxes(Fn, 1, 2) + Qs[1:] + Qx[1:]
        C = P[:-1] @ np.swapaxes(Fn, 1, 2) @ np.linalg.inv(Pprior)
        e = np.zeros((n, nx))
        Ps = P.copy()
        for k in range(n - 2, -1, -1):
            Ck = C[k]
            e[k] = Ck @ (e[k + 1] + delta[k + 1])
            Ps[k] = P[k] + Ck @ (Ps[k + 1] - Pprior[k]) @ Ck.T
        pos = np.asarray(s["p"]) + e[:, _P]
        vel = np.asarray(s["v"]) + e[:, _V]
        Rm = np.asarray(s["R"])
        Rs = Rotation.from_rotvec(e[:, _TH]).as_matrix() @ Rm
        idx = [0, 1, 2, 6, 7, 8]
        cov = Ps[:, idx][:, :, idx]
        sig = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
        return NavTrajectory(t, pos, vel, Rs, sig, cov)
