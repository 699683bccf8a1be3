"""Motion correction (deskew) of spinning / scanning LiDAR sweeps.

Methods section 2 (Mureşan et al.) with the constant-velocity variant of
section 3 (Li et al.) / KISS-ICP. Every point of a sweep is moved to one
*target time* ``T_target`` as if the whole sweep had been measured at once:

    p_i' = T_Lt_L(t_i) p_i,   T_Lt_L(t) = T_base_lidar^-1 T_odom_base(T_target)^-1
                                          T_odom_base(t) T_base_lidar

where ``T_odom_base(t)`` is the ego-motion over the sweep (IMU angular rate
integrated on SO(3) + translation from odometry pose or twist), evaluated with
:class:`lidar_registration.se3.PoseTrajectory` (the one interpolation mechanism
the georeference node uses too). For a constant twist the same is the Lie-group
fraction of the methods, ``C_i = exp(((t_i - T_target) / dt) log M)``
(:func:`lidar_registration.se3.se3_fraction_apply`), used by the constant-velocity
fallback (:class:`ConstantVelocityModel`) when no IMU and no odometry arrive.

Per-point times come from the cloud's time field or, for a layout without one,
from the point's azimuth position in the sweep (:func:`azimuth_stamps_ns`,
``TS_i = TS_frame + column_i * dt / N_columns``). The source of the times and of
the motion is always reported (:class:`DeskewResult`), never silent.

The core works on numpy arrays only; the node (``nodes/motion_correction.py``)
does the message conversion.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import se3

__all__ = [
    "ConstantVelocityModel",
    "DeskewResult",
    "EgoMotion",
    "MotionCorrectionConfig",
    "MotionCorrector",
    "MotionUnavailable",
    "append_time_field",
    "azimuth_stamps_ns",
    "deskew_points",
    "deskew_twist",
    "relative_sweep_poses",
    "rewrite_time_field",
    "sweep_start_ns",
    "target_stamp_ns",
]

_LOG = logging.getLogger(__name__)

TARGET_TIMES = ("start", "middle", "end", "header")
STAMP_CONVENTIONS = ("start", "middle", "end")
TIME_SOURCES = ("auto", "field", "azimuth", "column_index")
TRANSLATION_SOURCES = ("pose", "twist", "none")


@dataclass(frozen=True)
class MotionCorrectionConfig:
    """Parameters of the ``motion_correction`` node (ROS parameters of the same names)."""

    #: time every point is moved to and the output header stamp: start | middle | end of
    #: the sweep (from the per-point times) or the input header stamp
    target_time: str = "end"
    #: per-point time source: auto (time field, else azimuth) | field | azimuth | column_index
    time_source: str = "auto"
    #: what the header stamp of an input sweep marks: start | middle | end of acquisition
    #: (only used for derived times; a time field carries its own absolute times)
    stamp_convention: str = "start"
    #: sweep duration dt for derived times (s)
    scan_period_s: float = 0.1
    #: rotation direction seen from above (z up): cw (Velodyne, Ouster) | ccw
    rotation_direction: str = "cw"
    #: azimuth (deg, atan2(y, x) in the sensor frame) at which a sweep starts
    sweep_start_azimuth_deg: float = 180.0
    #: horizontal field of view of one sweep (deg): 360 spinning, 145 for the 4-layer sensor
    fov_deg: float = 360.0
    #: > 0: quantise the azimuth into N columns (TS_i = TS + column_i dt / N); 0: continuous
    n_columns: int = 0
    #: time_source column_index: the point field holding column_i ("" = index in the row)
    column_field: str = ""
    #: LiDAR clock -> IMU/odometry clock: t_true = t_lidar + offset (s)
    lidar_clock_offset_s: float = 0.0
    #: true distance = odom_scale x odometry distance (calibration ``odom_scale``)
    odom_scale: float = 1.0
    #: use the IMU angular rate for the rotation during the sweep
    use_imu: bool = True
    #: translation during the sweep from the odometry: pose | twist | none
    translation_source: str = "pose"
    #: an IMU gap longer than this inside a sweep: IMU not used for that sweep (s)
    max_imu_gap_s: float = 0.05
    #: ego-motion may be extrapolated (constant rate) this far past the data (s)
    max_extrapolation_s: float = 0.03
    #: the node waits up to this long (in data time) for IMU/odometry to cover a sweep (s)
    max_wait_s: float = 0.1
    #: ego-motion samples kept (s)
    buffer_s: float = 2.0
    #: with no IMU and no odometry, estimate a constant velocity from previous scans
    constant_velocity_fallback: bool = True
    #: voxel size (m) and max correspondence distance (m) of the fallback's scan matching
    cv_voxel_m: float = 0.5
    cv_max_correspondence_m: float = 1.5
    #: reject a sweep whose per-point times span more than this (s)
    max_sweep_s: float = 0.5
    #: pose quantum for the per-point transforms (ns); 0 = exact pose for every point
    time_quantum_ns: int = 10000
    #: output frame: "" = the input frame, else the base frame (points moved by T_base_lidar)
    output_frame: str = ""
    #: the IMU / vehicle frame
    base_frame: str = "base_link"
    #: add a float32 ``time`` field (s, relative to the new stamp) when the input has none
    add_time_field: bool = True

    def __post_init__(self) -> None:
        if self.target_time not in TARGET_TIMES:
            raise ValueError(f"target_time must be one of {TARGET_TIMES}, "
                             f"not {self.target_time!r}")
        if self.time_source not in TIME_SOURCES:
            raise ValueError(f"time_source must be one of {TIME_SOURCES}")
        if self.stamp_convention not in STAMP_CONVENTIONS:
            raise ValueError(f"stamp_convention must be one of {STAMP_CONVENTIONS}")
        if self.rotation_direction not in ("cw", "ccw"):
            raise ValueError("rotation_direction must be 'cw' or 'ccw'")
        if self.translation_source not in TRANSLATION_SOURCES:
            raise ValueError(f"translation_source must be one of {TRANSLATION_SOURCES}")
        if not 0.0 < self.scan_period_s <= 10.0:
            raise ValueError("scan_period_s must be in (0, 10]")
        if not 0.0 < self.fov_deg <= 360.0:
            raise ValueError("fov_deg must be in (0, 360]")
        if not 0.5 <= self.odom_scale <= 2.0:
            raise ValueError("odom_scale must be within [0.5, 2]")
        if self.n_columns < 0 or self.time_quantum_ns < 0:
            raise ValueError("n_columns and time_quantum_ns must be >= 0")
        for name in ("max_imu_gap_s", "max_extrapolation_s", "max_wait_s", "buffer_s",
                     "cv_voxel_m", "cv_max_correspondence_m", "max_sweep_s"):
            if getattr(self, name) <= 0.0 and name not in ("max_extrapolation_s", "max_wait_s"):
                raise ValueError(f"{name} must be > 0")
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0")


class MotionUnavailable(Exception):
    """No ego-motion for a sweep; ``reason`` is a short snake_case code."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --------------------------------------------------------------------------- times

def sweep_start_ns(header_ns: int, scan_period_s: float, stamp_convention: str) -> int:
    """Acquisition start of a sweep from its header stamp and the stamp convention."""
    dt_ns = round(scan_period_s * 1e9)
    offset = {"start": 0, "middle": dt_ns // 2, "end": dt_ns}[stamp_convention]
    return int(header_ns) - offset


def azimuth_stamps_ns(points_lidar: np.ndarray, header_ns: int,
                      config: MotionCorrectionConfig) -> np.ndarray:
    """Per-point times from the azimuth position in the sweep (no time field).

    ``TS_i = TS_frame + f_i * dt`` with ``f_i`` the fraction of the field of view
    swept from ``sweep_start_azimuth_deg`` in ``rotation_direction`` to the point;
    with ``n_columns > 0`` the fraction is quantised, ``f_i = column_i / N_columns``.
    ``TS_frame`` is the sweep start from the header stamp and ``stamp_convention``.
    """
    p = np.asarray(points_lidar)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    if config.rotation_direction == "cw":
        swept = np.mod(config.sweep_start_azimuth_deg - az, 360.0)
    else:
        swept = np.mod(az - config.sweep_start_azimuth_deg, 360.0)
    frac = np.clip(swept / config.fov_deg, 0.0, 1.0)
    if config.n_columns > 0:   # nearest column: a column fires at its own azimuth
        frac = np.clip(np.round(frac * config.n_columns), 0, config.n_columns - 1)
        frac = frac / config.n_columns
    frac = np.where(np.isfinite(frac), frac, 0.0)
    t0 = sweep_start_ns(header_ns, config.scan_period_s, config.stamp_convention)
    return t0 + np.round(frac * config.scan_period_s * 1e9).astype(np.int64)


def column_index_stamps_ns(columns: np.ndarray, n_columns: int, header_ns: int,
                           config: MotionCorrectionConfig) -> np.ndarray:
    """``TS_i = TS_frame + column_i * dt / N_columns`` from per-point column indices."""
    n = max(int(n_columns), 1)
    col = np.asarray(columns, dtype=np.float64)
    t0 = sweep_start_ns(header_ns, config.scan_period_s, config.stamp_convention)
    return t0 + np.round(col * (config.scan_period_s * 1e9 / n)).astype(np.int64)


def target_stamp_ns(stamps_ns: np.ndarray, header_ns: int, target_time: str,
                    valid: np.ndarray | None = None) -> int:
    """The target time of a sweep: first / middle / last per-point time, or the header stamp."""
    if target_time == "header":
        return int(header_ns)
    s = stamps_ns if valid is None else stamps_ns[valid]
    if len(s) == 0:
        return int(header_ns)
    lo, hi = int(s.min()), int(s.max())
    return {"start": lo, "middle": lo + (hi - lo) // 2, "end": hi}[target_time]


# --------------------------------------------------------------------------- deskew cores

def _left_right_factors(trajectory: se3.PoseTrajectory, target_ns: int,
                        T_base_lidar: np.ndarray | None, T_out_lidar: np.ndarray | None,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """``(L, T_bl)``: ``T_out_L(t) = L T_ob(t) T_bl``, ``L = T_out_L T_bl^-1 T_ob(tgt)^-1``."""
    global _OUT_BL_INV
    T_bl = np.eye(4) if T_base_lidar is None else np.asarray(T_base_lidar, float)
    T_out = np.eye(4) if T_out_lidar is None else np.asarray(T_out_lidar, float)
    key = (T_bl.tobytes(), T_out.tobytes())
    if _OUT_BL_INV is None or _OUT_BL_INV[0] != key:    # the extrinsics: once, not per sweep
        _OUT_BL_INV = (key, T_out @ se3.invert_T(T_bl))
    T_ob_target = trajectory.pose_T(int(target_ns))
    return _OUT_BL_INV[1] @ se3.invert_T(T_ob_target), T_bl


#: ``(key, T_out @ T_bl^-1)`` of the last extrinsics _left_right_factors saw (keyed by their
#: bytes: a changed /tf_static or output frame makes a new one)
_OUT_BL_INV: tuple[tuple[bytes, bytes], np.ndarray] | None = None


def relative_sweep_poses(trajectory: se3.PoseTrajectory, stamps_ns: np.ndarray, target_ns: int,
                         T_base_lidar: np.ndarray | None = None,
                         T_out_lidar: np.ndarray | None = None) -> np.ndarray:
    """``T_out_L(t_i) = T_out_Lt T_Lt_L(t_i)`` at ``stamps_ns``: (N, 3, 4) float64.

    ``trajectory`` is ``T_odom_base(t)``; ``T_Lt_L(t) = T_bl^-1 T_ob(target)^-1 T_ob(t) T_bl``.
    ``T_out_lidar`` (default identity) expresses the result in another frame rigidly
    attached to the sensor at the target time (e.g. ``T_base_lidar`` for base_link output).
    Evaluated by :meth:`lidar_registration.se3.PoseTrajectory.chain_T` (the constant
    factors folded into the per-segment slerp quaternions).
    """
    L, T_bl = _left_right_factors(trajectory, target_ns, T_base_lidar, T_out_lidar)
    return trajectory.chain_T(np.asarray(stamps_ns, np.int64), L, T_bl)


def _apply_cols(A_cols: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                out: np.ndarray) -> np.ndarray:
    """``out[i] = A_i @ [x_i, y_i, z_i, 1]`` for per-point 3x4 transforms given
    component-major, ``A_cols`` (12, N) (row ``4 r + c`` = element (r, c)), in the dtype of
    ``out`` (N, 3).

    Per output coordinate three multiply-adds on contiguous columns, in the order
    ``((a0 x + a1 y) + a2 z) + a3``, into a single scratch column.
    """
    tmp = np.empty(len(x), dtype=out.dtype)
    for i in range(3):
        r = 4 * i
        o = out[:, i]
        np.multiply(A_cols[r], x, out=o)
        np.multiply(A_cols[r + 1], y, out=tmp)
        o += tmp
        np.multiply(A_cols[r + 2], z, out=tmp)
        o += tmp
        o += A_cols[r + 3]
    return out


def deskew_points(points_lidar: np.ndarray, stamps_ns: np.ndarray, target_ns: int,
                  trajectory: se3.PoseTrajectory, T_base_lidar: np.ndarray | None = None,
                  T_out_lidar: np.ndarray | None = None, time_quantum_ns: int = 10000,
                  ) -> np.ndarray:
    """Move every point to the sensor frame at ``target_ns`` along ``trajectory``.

    ``points_lidar`` (N, 3) in the sensor frame at their own times ``stamps_ns``;
    ``trajectory`` is ``T_odom_base(t)`` covering the times (clamped otherwise).
    With ``time_quantum_ns > 0`` the per-point poses are evaluated on a grid of
    that spacing over the sweep and each point takes the pose of its nearest grid
    time (at 10 us and 15 m/s, 30 deg/s: < 0.1 mm at 1 m, < 0.3 mm at 100 m), which
    keeps a 130k-point sweep within a few milliseconds. NaN points stay NaN.
    Returns (N, 3) in the dtype of the input (float32 stays float32).

    Only the grid times some point takes are evaluated (a sensor firing all its lasers
    at once, e.g. 64 per firing, uses a fifth of a 10 us grid); each pose is computed on
    its own, so the poses, and the points, are those of the whole grid.

    Precision: the poses are float64; a float32 cloud is moved in float32 (as it is
    stored), ``|error| <= 4 * 2^-24 * (|p| + |t|)``, i.e. <= 25 um at 100 m, the order
    of the float32 spacing of the coordinates themselves (7.6 um at 100 m).
    """
    pts = np.asarray(points_lidar)
    dtype = np.dtype(np.float32 if pts.dtype == np.float32 else np.float64)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    n = len(pts)
    if n == 0:
        return pts.astype(dtype, copy=True)
    p = pts if pts.dtype == dtype else pts.astype(dtype)
    out = np.empty((3, n), dtype=dtype).T      # (N, 3), each coordinate one contiguous column
    L, T_bl = _left_right_factors(trajectory, target_ns, T_base_lidar, T_out_lidar)
    if time_quantum_ns <= 0:
        cols = trajectory.chain_cols(stamps, L, T_bl).astype(dtype)
        return _apply_cols(cols, p[:, 0], p[:, 1], p[:, 2], out)
    t_lo = int(stamps.min())
    span = int(stamps.max()) - t_lo
    quantum = max(int(time_quantum_ns), span // 200_000 + 1)  # bounded knot count
    n_knots = span // quantum + 2
    idx = stamps - t_lo
    idx += quantum // 2
    idx //= quantum                             # the nearest grid time of every point
    counts = np.bincount(idx, minlength=n_knots)
    used = np.flatnonzero(counts)
    if len(used) == n_knots:                    # every grid time used: evaluate them all
        knots = t_lo + np.arange(n_knots, dtype=np.int64) * quantum
        cols = trajectory.chain_cols(knots, L, T_bl).astype(dtype)
        G = np.take(cols, idx, axis=1)
    else:
        cols = trajectory.chain_cols(t_lo + used * quantum, L, T_bl).astype(dtype)
        if n >= 8 * len(used) and bool(np.all(idx[1:] >= idx[:-1])):
            G = np.repeat(cols, counts[used], axis=1)   # times in order, long runs
        else:
            G = np.take(cols, (np.cumsum(counts > 0) - 1)[idx], axis=1)
    return _apply_cols(G, p[:, 0], p[:, 1], p[:, 2], out)


def deskew_twist(points_lidar: np.ndarray, stamps_ns: np.ndarray, target_ns: int,
                 M: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant-twist deskew, the Lie-group fraction of the methods.

    ``M = T_L(t0)_L(t0+dt)``: the sensor pose at the end of an interval of ``dt_s``
    seconds expressed in the sensor frame at its start (constant velocity). Each
    point is moved by ``C_i = exp(((t_i - T_target) / dt) log M)`` into the sensor
    frame at ``target_ns``.
    """
    f = (np.asarray(stamps_ns, np.int64) - int(target_ns)).astype(float) / (dt_s * 1e9)
    pts = np.asarray(points_lidar)
    out = se3.se3_fraction_apply(M, f, pts)
    return out.astype(pts.dtype if pts.dtype == np.float32 else np.float64, copy=False)


# --------------------------------------------------------------------------- ego-motion

@dataclass
class _Series:
    """A bounded, time-sorted buffer of samples (stamps_ns + rows)."""

    width: int
    maxlen: int = 20000
    stamps: deque = field(default_factory=deque)
    rows: deque = field(default_factory=deque)

    def add(self, stamp_ns: int, row: np.ndarray) -> bool:
        if self.stamps and stamp_ns <= self.stamps[-1]:
            return False
        self.stamps.append(int(stamp_ns))
        self.rows.append(np.asarray(row, float).reshape(self.width))
        while len(self.stamps) > self.maxlen:
            self.stamps.popleft()
            self.rows.popleft()
        return True

    def trim_before(self, stamp_ns: int) -> None:
        while len(self.stamps) > 2 and self.stamps[1] < stamp_ns:
            self.stamps.popleft()
            self.rows.popleft()

    def window(self, start_ns: int, end_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Samples from the last one <= start to the first one >= end."""
        if not self.stamps:
            return np.zeros(0, np.int64), np.zeros((0, self.width))
        s = np.fromiter(self.stamps, np.int64, len(self.stamps))
        lo = max(int(np.searchsorted(s, start_ns, side="right")) - 1, 0)
        hi = min(int(np.searchsorted(s, end_ns, side="left")) + 1, len(s))
        rows = np.array([self.rows[i] for i in range(lo, hi)]).reshape(-1, self.width)
        return s[lo:hi], rows

    @property
    def last_ns(self) -> int | None:
        return self.stamps[-1] if self.stamps else None

    def clear(self) -> None:
        self.stamps.clear()
        self.rows.clear()


class EgoMotion:
    """IMU angular-rate and odometry buffers -> ``T_odom_base(t)`` over a sweep.

    Rotation: the IMU rate integrated on SO(3) (trapezoidal rate, exact exponential
    per step), anchored at the odometry attitude; if the IMU is absent or has a gap
    longer than ``max_imu_gap_s`` inside the sweep, the odometry attitude (slerp).
    Translation: odometry position (``pose``), or the odometry body-frame velocity
    integrated with the attitude (``twist``), or none.
    """

    def __init__(self, config: MotionCorrectionConfig) -> None:
        self.config = config
        self.imu = _Series(3)          # angular rate (rad/s) in base_link
        self.odom = _Series(13)        # x y z qx qy qz qw vx vy vz wx wy wz (twist in child)
        # rows of add_odometry_quat whose quaternion is still the message's (unit) one: it
        # becomes the quaternion of its rotation matrix, for all of them in one batch, when
        # the rows are next read (_odom_rows)
        self._odom_unconverted: list[np.ndarray] = []
        self._buffer_ns = int(self.config.buffer_s * 1e9)

    def add_imu(self, stamp_ns: int, angular_velocity: np.ndarray) -> bool:
        """Add one gyro sample (rad/s, base frame). False for a non-increasing stamp."""
        w = np.asarray(angular_velocity, float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            return False
        ok = self.imu.add(stamp_ns, w)
        self.imu.trim_before(stamp_ns - int(self.config.buffer_s * 1e9))
        return ok

    def add_odometry(self, stamp_ns: int, T_odom_base: np.ndarray,
                     linear_velocity: np.ndarray | None = None,
                     angular_velocity: np.ndarray | None = None) -> bool:
        """Add one odometry sample (pose ``T_odom_base``, twist in the base frame).

        Positions and velocities are multiplied by ``odom_scale`` (true distance =
        scale x odometry distance).
        """
        T = np.asarray(T_odom_base, float)
        v = np.zeros(3) if linear_velocity is None else np.asarray(linear_velocity, float)
        w = np.zeros(3) if angular_velocity is None else np.asarray(angular_velocity, float)
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            return False
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        k = self.config.odom_scale          # distances scaled at ingestion
        ok = self.odom.add(stamp_ns, np.concatenate([k * T[:3, 3], q, k * v, w]))
        self.odom.trim_before(stamp_ns - int(self.config.buffer_s * 1e9))
        return ok

    def add_odometry_quat(self, stamp_ns: int, unit_quat_xyzw: np.ndarray,
                          position: np.ndarray, linear_velocity: np.ndarray,
                          angular_velocity: np.ndarray) -> bool:
        """:meth:`add_odometry` of the pose ``(unit quaternion, position)`` as an Odometry
        message carries it, with the same stored numbers as
        ``add_odometry(stamp, msgs.convert.pose_to_matrix(pose), v, w)``.

        ``unit_quat_xyzw``: the message's orientation normalised as ``pose_to_matrix``
        does (:func:`lidar_registration.se3.normalized_quat`). The stored quaternion is that
        of the pose's rotation matrix (as :meth:`add_odometry` stores it); it is computed
        when the samples are next used, for all new samples in one batch
        (:func:`lidar_registration.se3.rotations_of_unit_quats`), not one ``Rotation`` per message.
        False for a non-increasing stamp or a non-finite value.
        """
        k = self.config.odom_scale          # distances scaled at ingestion
        row = np.empty(13)
        row[0:3] = position
        row[0:3] *= k
        row[3:7] = unit_quat_xyzw
        row[7:10] = linear_velocity
        row[7:10] *= k
        row[10:13] = angular_velocity
        if not np.isfinite(row).all():
            return False
        if not self.odom.add(stamp_ns, row):
            return False
        pending = self._odom_unconverted
        pending.append(self.odom.rows[-1])
        self.odom.trim_before(stamp_ns - self._buffer_ns)
        if len(pending) > len(self.odom.rows):      # the oldest ones left the buffer
            del pending[:len(pending) - len(self.odom.rows)]
        return True

    def _odom_window(self, start_ns: int, end_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """``self.odom.window`` with the quaternions of add_odometry_quat's rows made."""
        pending = self._odom_unconverted
        if pending:
            _, rot = se3.rotations_of_unit_quats(np.array([r[3:7] for r in pending]))
            for r, q in zip(pending, rot.as_quat()):
                r[3:7] = q
            pending.clear()
        return self.odom.window(start_ns, end_ns)

    def clear(self) -> None:
        """Forget all samples (time jump)."""
        self.imu.clear()
        self.odom.clear()
        self._odom_unconverted.clear()

    @property
    def has_imu(self) -> bool:
        return bool(self.imu.stamps) and self.config.use_imu

    @property
    def has_odom(self) -> bool:
        return bool(self.odom.stamps)

    def covered_until_ns(self) -> int | None:
        """The latest time up to which every configured source has data."""
        ends = []
        if self.has_imu:
            ends.append(self.imu.last_ns)
        if self.has_odom and self.config.translation_source != "none":
            ends.append(self.odom.last_ns)
        return min(ends) if ends else None

    def _covers(self, stamps: np.ndarray, start_ns: int, end_ns: int) -> bool:
        ext = int(self.config.max_extrapolation_s * 1e9)
        return len(stamps) > 0 and stamps[0] <= start_ns + ext and stamps[-1] >= end_ns - ext

    def _imu_rotation(self, start_ns: int, end_ns: int
                      ) -> tuple[np.ndarray, Rotation] | str:
        """``(stamps, rotations relative to the first)``, or why not (a short code)."""
        st, w = self.imu.window(start_ns, end_ns)
        if not self._covers(st, start_ns, end_ns) or len(st) < 1:
            return "imu_not_covering"
        if len(st) > 1 and np.max(np.diff(st)) > self.config.max_imu_gap_s * 1e9:
            return "imu_gap"
        # extend with the end rates to the sweep bounds (bounded by max_extrapolation_s)
        if st[0] > start_ns:
            st = np.concatenate([[start_ns], st])
            w = np.vstack([w[:1], w])
        if st[-1] < end_ns:
            st = np.concatenate([st, [end_ns]])
            w = np.vstack([w, w[-1:]])
        dt = np.diff(st) * 1e-9
        steps = Rotation.from_rotvec(0.5 * (w[:-1] + w[1:]) * dt[:, None])
        # sequential composition of a few dozen increments (per sample, not per point), on
        # Python floats: the arithmetic of se3.quat_multiply, term for term, without the
        # per-sample array overhead
        x1, y1, z1, w1 = 0.0, 0.0, 0.0, 1.0
        quats = [(x1, y1, z1, w1)]
        for x2, y2, z2, w2 in steps.as_quat().tolist():
            x1, y1, z1, w1 = (w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                              w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                              w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                              w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)
            quats.append((x1, y1, z1, w1))
        return st, Rotation.from_quat(np.array(quats))

    def _odom_trajectory(self, start_ns: int, end_ns: int) -> se3.PoseTrajectory | None:
        st, rows = self._odom_window(start_ns, end_ns)
        if not self._covers(st, start_ns, end_ns):
            return None
        if len(st) == 1:
            st = np.array([st[0], st[0] + 1])
            rows = np.vstack([rows, rows])
        traj = se3.PoseTrajectory(st, Rotation.from_quat(rows[:, 3:7]), rows[:, :3])
        return _extend(traj, rows, start_ns, end_ns)

    def trajectory(self, start_ns: int, end_ns: int) -> tuple[se3.PoseTrajectory, str]:
        """``(T_odom_base(t) covering [start, end], source)``; raises :class:`MotionUnavailable`.

        ``source`` names what was used, e.g. ``"imu+odom_pose"``, ``"odom_pose"``,
        ``"imu+odom_pose(imu_gap->odom)"``, ``"imu_only"``.
        """
        cfg = self.config
        imu_rot = self._imu_rotation(start_ns, end_ns) if self.has_imu else None
        imu_note = ""
        if isinstance(imu_rot, str):
            imu_note = f"({imu_rot}->odom)"
            imu_rot = None
        odom_traj = (self._odom_trajectory(start_ns, end_ns)
                     if self.has_odom else None)
        if imu_rot is None and odom_traj is None:
            if self.has_imu or self.has_odom:
                raise MotionUnavailable("ego_motion_not_covering",
                                        f"IMU/odometry do not cover [{start_ns}, {end_ns}] ns")
            raise MotionUnavailable("no_ego_motion", "no IMU and no odometry received")
        if imu_rot is None:
            if cfg.translation_source == "none":
                rot = odom_traj.rotations
                return (se3.PoseTrajectory(odom_traj.stamps_ns, rot,
                                           np.zeros((len(rot), 3))), "odom_rotation" + imu_note)
            return odom_traj, "odom_pose" + imu_note
        st, rel = imu_rot
        if odom_traj is None or cfg.translation_source == "none":
            src = "imu_only" if odom_traj is None else "imu"
            return se3.PoseTrajectory(st, rel, np.zeros((len(st), 3))), src
        # the odometry at the IMU times (each query on its own: the first is the anchor)
        quats, trans, _ = odom_traj.interpolate_quat(st)
        R = Rotation.from_quat(quats[0]) * rel
        if cfg.translation_source == "pose":
            return se3.PoseTrajectory(st, R, trans), "imu+odom_pose"
        # twist: integrate the body-frame velocity with the IMU attitude (midpoint)
        ost, rows = self._odom_window(start_ns, end_ns)
        v = np.column_stack([np.interp(st, ost, rows[:, 7 + k]) for k in range(3)])
        v_ref = R.apply(v)
        dt = np.diff(st) * 1e-9
        steps = 0.5 * (v_ref[:-1] + v_ref[1:]) * dt[:, None]
        trans = trans[0] + np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
        return se3.PoseTrajectory(st, R, trans), "imu+odom_twist"


def _extend(traj: se3.PoseTrajectory, rows: np.ndarray, start_ns: int, end_ns: int
            ) -> se3.PoseTrajectory:
    """Extend a trajectory at constant velocity (from its end segments) to [start, end]."""
    st = traj.stamps_ns
    if st[0] <= start_ns and st[-1] >= end_ns:
        return traj
    T = se3.make_T(traj.rotations, traj.translations)
    stamps = list(st)
    mats = list(T)
    if st[-1] < end_ns:
        d = se3.se3_log(se3.invert_T(T[-2]) @ T[-1]) / ((st[-1] - st[-2]) * 1e-9)
        mats.append(T[-1] @ se3.se3_exp(d * (end_ns - st[-1]) * 1e-9))
        stamps.append(end_ns)
    if st[0] > start_ns:
        d = se3.se3_log(se3.invert_T(T[0]) @ T[1]) / ((st[1] - st[0]) * 1e-9)
        mats.insert(0, T[0] @ se3.se3_exp(-d * (st[0] - start_ns) * 1e-9))
        stamps.insert(0, start_ns)
    return se3.PoseTrajectory.from_matrices(np.array(stamps, np.int64), np.array(mats))


# --------------------------------------------------------------------------- fallback

class ConstantVelocityModel:
    """KISS-ICP-style constant-velocity model from previous scans (no IMU, no odometry).

    Each new sweep is deskewed with the twist of the last inter-scan motion; the
    deskewed sweep is then registered (open3d point-to-plane ICP, initial guess the
    predicted motion) against the previous deskewed sweep, and that relative pose
    becomes the velocity for the next sweep. The first sweep is passed unchanged.
    """

    def __init__(self, voxel_m: float = 0.5, max_correspondence_m: float = 1.5) -> None:
        self.voxel_m = voxel_m
        self.max_correspondence_m = max_correspondence_m
        self._prev = None               # previous raw sweep: (points, stamps_ns, target_ns)
        self._M: np.ndarray | None = None   # T_prev_curr of the last pair
        self._M_dt_s = 0.1
        self.fitness = float("nan")

    @property
    def has_velocity(self) -> bool:
        return self._M is not None

    def reset(self) -> None:
        """Forget history (time jump, mode change)."""
        self._prev = None
        self._M = None

    def predicted_motion(self, dt_s: float) -> np.ndarray:
        """Predicted ``T_prev_curr`` after ``dt_s`` at the current velocity (I if none)."""
        if self._M is None:
            return np.eye(4)
        return se3.se3_exp(se3.se3_log(self._M) * (dt_s / self._M_dt_s))

    def _cloud(self, points: np.ndarray, good: np.ndarray):
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[good].astype(np.float64)))
        pc = pc.voxel_down_sample(self.voxel_m)
        if len(pc.points) >= 20:
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(self.voxel_m * 3.0, 20))
        return pc

    def deskew(self, points_lidar: np.ndarray, stamps_ns: np.ndarray, target_ns: int,
               valid: np.ndarray, iterations: int = 3) -> np.ndarray:
        """Deskew with the constant velocity, refined by registration; return the sweep.

        Deskew and registration alternate ``iterations`` times: both the previous and
        the current raw sweep are deskewed with the current velocity estimate, the
        current one is registered to the previous one (open3d point-to-plane ICP,
        initial guess the predicted motion), and the resulting relative pose is the
        new velocity. The first sweep (no velocity yet) is returned unchanged.
        """
        import open3d as o3d

        pts = np.asarray(points_lidar)
        good = valid & np.all(np.isfinite(pts), axis=1)
        st = np.asarray(stamps_ns, np.int64)
        prev = self._prev
        dt_s = ((target_ns - prev[2]) * 1e-9 if prev is not None and target_ns > prev[2]
                else None)
        if dt_s is not None and dt_s > 1.0:
            dt_s = None            # too old to share a velocity with
        if dt_s is not None:
            for _ in range(max(iterations, 1)):
                if self._M is None:
                    cur, old = pts, prev[0]
                else:
                    cur = deskew_twist(pts[good], st[good], target_ns, self._M, self._M_dt_s)
                    old = deskew_twist(prev[0], prev[1], prev[2], self._M, self._M_dt_s)
                pc_cur = self._cloud(cur, good if self._M is None else np.ones(len(cur), bool))
                pc_old = self._cloud(old, np.ones(len(old), bool))
                if len(pc_cur.points) < 20 or len(pc_old.points) < 20:
                    break
                reg = o3d.pipelines.registration.registration_icp(
                    pc_cur, pc_old, self.max_correspondence_m, self.predicted_motion(dt_s),
                    o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                    o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
                self.fitness = float(reg.fitness)
                if reg.fitness < 0.3:
                    break
                self._M = np.asarray(reg.transformation).copy()
                self._M_dt_s = dt_s
        self._prev = (pts[good].astype(np.float64), st[good], int(target_ns))
        if self._M is None:
            return pts.astype(pts.dtype, copy=True)
        return deskew_twist(pts, st, target_ns, self._M, self._M_dt_s)


# --------------------------------------------------------------------------- orchestration

@dataclass
class DeskewResult:
    """One deskewed sweep and how it was obtained."""

    points: np.ndarray            # (N, 3) deskewed, in the output frame at target_ns
    stamps_ns: np.ndarray         # (N,) per-point absolute times used (int64)
    valid: np.ndarray             # (N,) points with a usable time (others left as measured)
    target_ns: int
    time_source: str              # "field:time", "azimuth", "column_index", ...
    motion_source: str            # "imu+odom_pose", "constant_velocity", ...
    span_s: float                 # max - min per-point time
    warnings: list[str] = field(default_factory=list)


class MotionCorrector:
    """The deskew pipeline of the node, on numpy arrays: times -> ego-motion -> points."""

    def __init__(self, config: MotionCorrectionConfig | None = None) -> None:
        self.config = config or MotionCorrectionConfig()
        self.ego = EgoMotion(self.config)
        self.cv = ConstantVelocityModel(self.config.cv_voxel_m,
                                        self.config.cv_max_correspondence_m)
        self.last_motion_source = ""

    def per_point_times(self, points_lidar: np.ndarray, header_ns: int,
                        field_stamps_ns: np.ndarray | None, field_valid: np.ndarray | None,
                        field_source: str, width: int = 0,
                        columns: np.ndarray | None = None,
                        ) -> tuple[np.ndarray, np.ndarray, str]:
        """``(stamps_ns, valid, source)`` (LiDAR clock) from the time field or the sweep.

        ``columns``: per-point column indices (the ``column_field``) for
        ``time_source == "column_index"``; without them the column is the index in the
        row of an organised cloud of ``width`` columns.
        """
        cfg = self.config
        n = len(points_lidar)
        if cfg.time_source in ("auto", "field") and field_stamps_ns is not None:
            valid = np.ones(n, bool) if field_valid is None else np.asarray(field_valid, bool)
            return np.asarray(field_stamps_ns, np.int64), valid, field_source
        if cfg.time_source == "field":
            raise MotionUnavailable("no_time_field", "time_source=field but the layout has none")
        finite = np.all(np.isfinite(points_lidar), axis=1)
        if cfg.time_source == "column_index":
            if columns is not None:
                n_col = cfg.n_columns or int(np.max(columns)) + 1 if len(columns) else 1
                return (column_index_stamps_ns(columns, n_col, header_ns, cfg), finite,
                        f"column_index:{cfg.column_field}")
            width = max(int(width or n), 1)
            return (column_index_stamps_ns(np.arange(n) % width, cfg.n_columns or width,
                                           header_ns, cfg), finite, "column_index")
        return azimuth_stamps_ns(points_lidar, header_ns, cfg), finite, "azimuth"

    def correct(self, points_lidar: np.ndarray, stamps_ns: np.ndarray, valid: np.ndarray,
                header_ns: int, time_source: str,
                T_base_lidar: np.ndarray | None = None, *,
                finite: np.ndarray | None = None) -> DeskewResult:
        """Deskew one sweep with known per-point times; raises :class:`MotionUnavailable`.

        ``finite``: ``np.isfinite(points_lidar).all(axis=1)`` when the caller has it already.
        """
        cfg = self.config
        warnings: list[str] = []
        use = (np.isfinite(points_lidar).all(axis=1) if finite is None
               else np.array(finite, dtype=bool))
        use &= valid
        all_used = bool(use.all())
        if not all_used and not use.any():
            raise MotionUnavailable("no_valid_points", "no finite point with a valid time")
        s = stamps_ns if all_used else stamps_ns[use]
        lo, hi = int(s.min()), int(s.max())
        span_s = (hi - lo) * 1e-9
        if span_s > cfg.max_sweep_s:
            raise MotionUnavailable("sweep_too_long",
                                    f"per-point times span {span_s:.3f} s > {cfg.max_sweep_s}")
        target = {"start": lo, "middle": lo + (hi - lo) // 2, "end": hi,
                  "header": int(header_ns)}[cfg.target_time]
        # ego-motion is on the IMU/odometry clock: t_true = t_lidar + offset
        off = round(cfg.lidar_clock_offset_s * 1e9)
        stamps_ns = np.asarray(stamps_ns, np.int64)
        stamps_true = stamps_ns + off if off else stamps_ns
        target_true = target + off
        t_lo, t_hi = min(lo, target) + off, max(hi, target) + off
        T_bl = np.eye(4) if T_base_lidar is None else np.asarray(T_base_lidar, float)
        T_out = T_bl if cfg.output_frame else None
        try:
            traj, source = self.ego.trajectory(t_lo, t_hi)
        except MotionUnavailable as exc:
            if exc.reason != "no_ego_motion" or not cfg.constant_velocity_fallback:
                raise
            pts = self.cv.deskew(points_lidar[use], stamps_true[use], target_true,
                                 np.ones(int(use.sum()), bool))
            source = "constant_velocity" if self.cv.has_velocity else "constant_velocity(init)"
            if T_out is not None:
                pts = se3.apply_T(T_out, pts).astype(pts.dtype)
            out = np.array(points_lidar, copy=True)
            out[use] = pts
            if not self.cv.has_velocity:
                warnings.append("constant-velocity fallback has no velocity yet: sweep unchanged")
            self.last_motion_source = source
            return DeskewResult(out, stamps_ns, use, target, time_source, source, span_s, warnings)
        if "imu_gap" in source:
            warnings.append("IMU gap inside the sweep: rotation from the odometry")
        elif "imu_not_covering" in source:
            warnings.append("IMU does not cover the sweep: rotation from the odometry")
        if use.all():
            out = deskew_points(points_lidar, stamps_true, target_true, traj, T_bl, T_out,
                                cfg.time_quantum_ns)
        else:
            out = np.array(points_lidar, copy=True)
            out[use] = deskew_points(points_lidar[use], stamps_true[use], target_true, traj,
                                     T_bl, T_out, cfg.time_quantum_ns)
        if T_out is not None and not all_used:
            out[~use] = se3.apply_T(T_out, points_lidar[~use])
        self.last_motion_source = source
        return DeskewResult(out, stamps_ns, use, target, time_source, source, span_s, warnings)


# --------------------------------------------------------------------------- time fields

def _signed_like(dt: np.dtype) -> np.dtype:
    return np.dtype(f"{dt.byteorder if dt.byteorder in '<>' else '='}i{dt.itemsize}")


def rewrite_time_field(array: np.ndarray, field_name: str, convention: str | None,
                       stamps_ns: np.ndarray, valid: np.ndarray, header_ns: int,
                       copy: bool = True) -> np.ndarray:
    """Rewrite a per-point time field for a new header stamp; returns a (maybe re-typed) copy
    (``copy=False``: rewritten in place, the result may be a re-typed view of ``array``).

    Relative fields get ``t_i - header_ns`` in their own unit (float: seconds, integer:
    nanoseconds), so that ``point_stamps_ns`` of the new cloud yields the same
    absolute times. An unsigned integer field that would need negative offsets
    (target after the first point) becomes the signed type of the same size at the
    same offset (uint32 ns -> int32 ns: +-2.1 s), so field names, offsets and the
    point step are unchanged. Absolute fields are left as they are. Points without
    a valid time keep their value.
    """
    arr = np.array(array, copy=True) if copy else array
    if convention != "relative" or field_name not in (arr.dtype.names or ()):
        return arr
    ftype = arr.dtype.fields[field_name][0]
    rel_ns = np.asarray(stamps_ns, np.int64) - int(header_ns)
    if ftype.kind == "f":
        vals = rel_ns * 1e-9
        valid = np.asarray(valid, dtype=bool)
        if not valid.all():
            vals = np.where(valid, vals, arr[field_name].astype(float))
        arr[field_name] = vals.astype(ftype)
        return arr
    if ftype.kind == "u" and np.any(rel_ns[valid] < 0):
        spec = {n: arr.dtype.fields[n][:2] for n in arr.dtype.names}
        new_dtype = np.dtype({
            "names": list(arr.dtype.names),
            "formats": [_signed_like(ftype) if n == field_name else spec[n][0]
                        for n in arr.dtype.names],
            "offsets": [spec[n][1] for n in arr.dtype.names],
            "itemsize": arr.dtype.itemsize})
        arr = arr.view(new_dtype) if arr.ndim else arr
        ftype = new_dtype.fields[field_name][0]
    info = np.iinfo(ftype)
    old = arr[field_name].astype(np.int64)
    arr[field_name] = np.clip(np.where(valid, rel_ns, old), info.min, info.max).astype(ftype)
    return arr


def append_time_field(array: np.ndarray, stamps_ns: np.ndarray, header_ns: int,
                      name: str = "time") -> np.ndarray:
    """Copy of ``array`` with a float32 ``name`` field (s relative to ``header_ns``) appended.

    The Velodyne-driver convention, recognised by ``point_stamps_ns``.
    """
    names = list(array.dtype.names)
    spec = [array.dtype.fields[n][:2] for n in names]
    off = array.dtype.itemsize
    new = np.zeros(array.shape, dtype=np.dtype({
        "names": names + [name], "formats": [s[0] for s in spec] + [np.float32],
        "offsets": [s[1] for s in spec] + [off], "itemsize": off + 4}))
    for n in names:
        new[n] = array[n]
    new[name] = ((np.asarray(stamps_ns, np.int64) - int(header_ns)) * 1e-9).astype(np.float32)
    return new
