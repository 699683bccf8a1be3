"""Map building: GNSS-anchored scan-to-map registration on a voxel map, tunnel fallback.

Input per scan: the cloud in the frame of its prior pose (``points/georeferenced``: map
frame, already deskewed by the georeference node) with the prior ``T_map_base`` and its
6x6 covariance (``odometry/georeferenced``); or, with no prior at all, the cloud in the
sensor frame (pure LiDAR odometry).

State: a rigid correction ``C`` of the prior, acting about the vehicle position ``p0``
(the prior's translation), so ``T_map_base = Tr(p0) C Tr(-p0) T_prior``; ``C`` is the
offset between where GNSS/INS puts the vehicle and where the map says it is. The map
starts once the prior's attitude sigma is below ``start_attitude_sigma_deg`` (scans
before are ``waiting``), with ``P`` = that prior's covariance. Per scan:

1. predict ``C``: constant (the georeferenced relative motion is trusted) while GNSS is
   good; a constant-velocity prediction of the corrected pose when GNSS is lost or
   absent (``outage_prior``). The drift covariance ``P`` grows by
   ``(drift_per_metre * d)^2`` per metre ``d`` travelled.
2. refine against the local map: open3d point-to-plane ICP (Tukey kernel), started from
   the LiDAR constant-velocity prediction (``icp_init``). The ICP step is fused with the
   prediction in information form,
   ``delta = (W_prior + H / s^2)^-1 (H / s^2) delta_icp``, so a degenerate direction
   (corridor, tunnel: small eigenvalue of ``H``) keeps the prediction there.
   ICP failure (fitness below ``min_fitness``) with a non-empty map tries the coarse
   FPFH + RANSAC registration (no prior), rate-limited.
3. anchor to GNSS: a Kalman update of ``C`` towards 0 with the GNSS covariance inflated
   by ``max(1, tau / dt)`` (correlated GNSS errors are worth one independent fix per
   correlation time ``tau = gnss_correlation_time_s * min(1, sigma / gnss_correlation_
   sigma_m)``, shorter for cm-level RTK): ``K = P (P + S_eff)^-1``, ``C <- C - K C``.
   The correction is bounded by the covariance: ``C`` (attitude and position) is pulled
   inside the ``max_correction_sigma`` 6-DoF Mahalanobis gate of ``S_gnss + P``. Every change of
   ``C`` that is not ICP's (the GNSS pull) is rate-limited to ``reanchor_step_m`` /
   ``reanchor_step_deg`` per scan.
4. insert the corrected cloud into the voxel map; optionally update the planar map.

Re-anchoring without tearing: after an outage ``P`` has grown, so ``K`` is close to 1
and the Kalman step asks for the full accumulated drift at once; the rate limit spreads
it over the following scans (e.g. 3 m at 5 cm/scan: 60 scans), each of which ICP also
keeps consistent with the map just built, so the map bends smoothly back onto the GNSS
frame instead of showing a step. The drift measured at reacquisition (the correction
change over the outage divided by the distance driven) is reported per outage.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration.arrays import BLAS_SERIAL_MNK as _BLAS_SERIAL_MNK
from lidar_registration.arrays import finite_rows
from lidar_registration.registration import (
    RegistrationConfig,
    RegistrationTarget,
    coarse_register,
    downsample,
    icp,
)
from lidar_registration.se3 import invert_T, se3_exp, se3_fraction_apply, se3_log
from lidar_registration.voxel_map import VoxelHashMap, VoxelMapConfig

try:  # the planar map (issue 8) is optional: the hook is used when the module exists
    from lidar_registration.planes import OnlinePlanarMap, PlanarMapConfig
except ImportError:  # pragma: no cover - exercised only without planes.py
    OnlinePlanarMap = None

    @dataclass(frozen=True)
    class PlanarMapConfig:  # type: ignore[no-redef]
        """Placeholder of the planar-map section while planes.py is absent."""

        enabled: bool = False


__all__ = ["MapBuildingConfig", "Mapper", "ScanRecord", "OutageRecord", "PlanarMapConfig",
           "map_crs"]

_log = logging.getLogger(__name__)

MODES = ("waiting", "init", "gnss", "lidar_odometry", "coarse", "prediction")


@dataclass(frozen=True)
class MapBuildingConfig:
    """Parameters of the map_building node (YAML: config/map_building.yaml)."""

    map_frame: str = "map"
    base_frame: str = "base_link"
    input_mode: str = "georeferenced"  # or "sensor": raw clouds, pure LiDAR odometry
    # CRS of the map frame (same names as the georeference node's, share them via /**)
    map_projection: str = "enu"  # enu | utm
    datum_lat_deg: float = float("nan")
    datum_lon_deg: float = float("nan")
    datum_h_m: float = float("nan")
    utm_epsg: int = 0  # 0: the zone of the datum
    output_dir: str = ""
    map_publish_period_s: float = 5.0
    map_publish_points_per_voxel: int = 1
    # map/planes (MarkerArray) at most this often, when the planar map changed (0: after
    # every applied planar-map update); the markers and their serialisation cost as much
    # as a scan's registration, and a viewer needs no 10 Hz
    planes_publish_period_s: float = 1.0
    # the planar map's EM steps in a worker process (lidar_registration.planes_worker): the
    # same planes; the registration no longer waits for them (with a second CPU)
    planes_worker: bool = False
    odometry_buffer_s: float = 10.0
    max_wait_s: float = 1.0
    voxel_map: VoxelMapConfig = VoxelMapConfig()
    # 1500 ICP source points (not the registration default 2000): 10 % faster, and on the
    # RTK / SPS drives as accurate (docs/MAPPING.md, figures)
    registration: RegistrationConfig = RegistrationConfig(max_source_points=1500)
    planes: PlanarMapConfig = PlanarMapConfig(enabled=False)
    min_range_m: float = 2.0
    max_range_m: float = 80.0
    local_map_radius_m: float = 40.0
    target_voxel_m: float = 0.6
    target_update_distance_m: float = 10.0
    target_update_scans: int = 20
    min_fitness: float = 0.3
    icp_sigma_floor_m: float = 0.02
    prior_step_sigma_m: float = 0.3  # per-scan uncertainty of the predicted correction
    prior_step_sigma_deg: float = 0.5
    cv_step_sigma_m: float = 1.0  # per-scan uncertainty of a constant-velocity prediction
    drift_per_metre: float = 0.005  # random-walk drift of scan-to-map registration
    drift_deg_per_metre: float = 0.005
    gnss_correlation_time_s: float = 30.0  # at and above gnss_correlation_sigma_m
    gnss_correlation_sigma_m: float = 0.5  # below: the correlation time scales with sigma
    gnss_lost_sigma_m: float = 3.0  # prior position sigma above this: GNSS lost
    max_correction_sigma: float = 4.0
    reanchor_step_m: float = 0.05
    reanchor_step_deg: float = 0.05
    outage_prior: str = "constant_velocity"  # or "georeferenced"
    # ICP's initial pose with GNSS: the LiDAR constant-velocity prediction, or the prior
    icp_init: str = "constant_velocity"  # constant_velocity | prior
    deskew: bool = True  # constant-velocity deskew of sensor-frame input with point times
    # the map starts once the prior's attitude has converged (GNSS/INS alignment)
    start_attitude_sigma_deg: float = 0.3  # largest attitude sigma of the prior to start
    start_max_wait_s: float = 5.0  # start anyway this long after the first prior
    coarse_enabled: bool = True
    coarse_every_scans: int = 10
    quality_every_scans: int = 5  # q_a / q_r (registration.quality_indexes) cadence
    keyframe_distance_m: float = 1.0
    max_path_poses: int = 100000

    def __post_init__(self) -> None:
        if self.input_mode not in ("georeferenced", "sensor"):
            raise ValueError(f"input_mode must be georeferenced or sensor, got "
                             f"{self.input_mode!r}")
        if self.map_projection not in ("enu", "utm"):
            raise ValueError("map_projection must be 'enu' or 'utm'")
        if self.map_publish_period_s < 0 or self.map_publish_points_per_voxel < 1:
            raise ValueError("map_publish_period_s must be >= 0, points_per_voxel >= 1")
        if self.planes_publish_period_s < 0:
            raise ValueError("planes_publish_period_s must be >= 0")
        if self.outage_prior not in ("constant_velocity", "georeferenced"):
            raise ValueError("outage_prior must be constant_velocity or georeferenced, got "
                             f"{self.outage_prior!r}")
        if self.icp_init not in ("constant_velocity", "prior"):
            raise ValueError(f"icp_init must be constant_velocity or prior, got "
                             f"{self.icp_init!r}")
        if not 0 < self.min_range_m < self.max_range_m:
            raise ValueError("need 0 < min_range_m < max_range_m")
        for name in ("local_map_radius_m", "target_voxel_m", "target_update_distance_m",
                     "icp_sigma_floor_m", "prior_step_sigma_m", "prior_step_sigma_deg",
                     "cv_step_sigma_m",
                     "gnss_correlation_time_s", "gnss_correlation_sigma_m",
                     "gnss_lost_sigma_m", "max_correction_sigma",
                     "reanchor_step_m", "reanchor_step_deg", "keyframe_distance_m",
                     "start_attitude_sigma_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.min_fitness <= 1:
            raise ValueError("min_fitness must be in [0, 1]")
        if self.start_max_wait_s < 0:
            raise ValueError("start_max_wait_s must be >= 0")
        if self.drift_per_metre < 0 or self.drift_deg_per_metre < 0:
            raise ValueError("drift rates must be >= 0")
        if min(self.target_update_scans, self.coarse_every_scans,
               self.quality_every_scans) < 1:
            raise ValueError("target_update_scans, coarse_every_scans and "
                             "quality_every_scans must be >= 1")


@dataclass
class ScanRecord:
    """Per-scan quality record."""

    stamp_ns: int
    mode: str
    n_points: int
    fitness: float = 0.0
    inlier_rmse_m: float = float("nan")
    n_inliers: int = 0
    degenerate: bool = False
    min_eig_translation: float = float("nan")
    correction_m: float = 0.0  # |translation of C|: map vs prior
    correction_deg: float = 0.0
    icp_step_m: float = 0.0  # what ICP changed relative to the prediction
    anchor_step_m: float = 0.0  # what the GNSS pull changed
    gnss_sigma_m: float = float("inf")
    drift_sigma_m: float = 0.0
    accepted: bool = False
    keyframe: bool = False
    gated: bool = False  # the correction hit the covariance gate
    q_a_m: float = float("nan")  # registration quality indexes (METHODS.md section 4)
    q_r_rad: float = float("nan")
    quality_regime: str = ""
    time_ms: float = 0.0
    T_map_base: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)

    def as_dict(self) -> dict:
        """JSON-friendly dict (without the pose)."""
        d = dataclasses.asdict(self)
        d.pop("T_map_base")
        return d


@dataclass
class OutageRecord:
    """A GNSS-free stretch carried by LiDAR odometry."""

    start_ns: int
    end_ns: int | None = None
    distance_m: float = 0.0
    drift_m: float | None = None  # correction change measured at reacquisition
    drift_percent: float | None = None


_EYE3 = np.eye(3)
try:  # scipy >= 1.16: Rotation.from_matrix(..., assume_valid=True)
    Rotation.from_matrix(_EYE3, assume_valid=True)
    _ASSUME_VALID = True
except TypeError:  # pragma: no cover - older scipy
    _ASSUME_VALID = False


def _rigid_apply(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points @ R.T + t`` for (N, 3) points, as ``R points^T`` on blocks of columns
    written into one (3, N) array: the result is its (N, 3) column-major transpose.

    A 120k-point HDL-64 scan: 0.6 ms, against 5.5 ms for ``(R points^T)^T + t`` on one
    BLAS thread (9.5 ms on two): one product per block below OpenBLAS's threading
    threshold, the translation added in place."""
    n = len(points)
    out = np.empty((3, n))
    step = max(1, _BLAS_SERIAL_MNK // 9)
    for i in range(0, n, step):
        np.matmul(R, points[i:i + step].T, out=out[:, i:i + step])
    out += np.asarray(t, float).reshape(3, 1)
    return out.T


def _centred_in_range(points: np.ndarray, p0: np.ndarray, min_range_m: float,
                      max_range_m: float) -> np.ndarray:
    """``points - p0`` (C-ordered (M, 3)) for the points within ``[min_range_m,
    max_range_m]`` of ``p0``.

    Computed on the coordinate rows (a (3, N) array: contiguous, a fast column-wise
    ``points - p0`` when ``points`` is the (N, 3) transpose of one, as the node passes),
    then gathered row by row into the C-ordered result open3d takes. The squared
    range is summed as ``(x^2 + z^2) + y^2``: bit for bit numpy's
    ``einsum("ij,ij->i", d, d)`` on an (N, 3) C-ordered array, which this replaces (same
    kept points at the range limits). An (N, 3) pass costs 3 to 4x a row-wise one (the
    inner loop of 3): on a 120k-point HDL-64 scan 2.0 ms before, 0.9 ms now (and the
    node's read of the cloud 1.2 -> 0.4 ms).
    """
    d = np.subtract(points.T, p0[:, None], order="C")
    x, y, z = d
    rng2 = x * x
    rng2 += z * z
    rng2 += y * y
    keep = (rng2 >= min_range_m ** 2) & (rng2 <= max_range_m ** 2)
    idx = None if keep.all() else np.flatnonzero(keep)
    out = np.empty((len(rng2) if idx is None else len(idx), 3))
    for c in range(3):  # (a gather per row: 30 % faster than np.compress into a column)
        out[:, c] = d[c] if idx is None else d[c][idx]
    return out


def _Tr(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _rotation_of(R: np.ndarray) -> Rotation:
    """``Rotation.from_matrix(R)``, the same quaternion at a fifth of the cost when ``R``
    is a rotation to 1e-13.

    scipy checks the determinant and that the Gram matrix ``R R^T`` is the identity
    within 1e-12, and only orthogonalises (SVD) a matrix failing that; ``assume_valid``
    skips the checks (~65 of ~85 us). A matrix whose Gram matrix is within 1e-13 of the
    identity (computed here; scipy's own product differs by rounding, ~1e-16) with a
    positive determinant passes scipy's checks unchanged, so skipping them gives the
    same result; any other matrix (or a scipy without ``assume_valid``) takes the full
    path."""
    if _ASSUME_VALID:
        (a, b, c), (d, e, f), (g, h, i) = R.tolist()
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        if det > 0.5 and float(np.abs(R @ R.T - _EYE3).max()) < 1e-13:
            return Rotation.from_matrix(R, assume_valid=True)
    return Rotation.from_matrix(R)


def _vec(T: np.ndarray) -> np.ndarray:
    """Small-motion 6-vector [rx, ry, rz, tx, ty, tz] of a transform (left perturbation)."""
    return np.concatenate([_rotation_of(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _mat(v: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(v[:3]).as_matrix()
    T[:3, 3] = v[3:]
    return T


def ros_cov_to_rt(cov6: np.ndarray) -> np.ndarray:
    """ROS pose covariance order [x y z rx ry rz] -> this module's [rx ry rz x y z]."""
    idx = np.array([3, 4, 5, 0, 1, 2])
    return np.asarray(cov6, float).reshape(6, 6)[np.ix_(idx, idx)]


def rt_cov_to_ros(cov6: np.ndarray) -> np.ndarray:
    """[rx ry rz x y z] -> ROS order [x y z rx ry rz]."""
    idx = np.array([3, 4, 5, 0, 1, 2])
    return np.asarray(cov6, float)[np.ix_(idx, idx)]


def map_crs(cfg: MapBuildingConfig):
    """The :class:`~lidar_registration.map_io.MapCRS` of the map frame, or None if unknown.

    UTM: ``utm_epsg``, or the WGS84 zone of the datum (EPSG 326zz north / 327zz south).
    ENU: the datum; unknown (None) while the datum parameters are NaN.
    """
    from lidar_registration.map_io import MapCRS

    lat, lon, h = cfg.datum_lat_deg, cfg.datum_lon_deg, cfg.datum_h_m
    known = bool(np.isfinite([lat, lon]).all())
    if cfg.map_projection == "utm":
        if cfg.utm_epsg:
            return MapCRS(epsg=cfg.utm_epsg)
        if not known:
            return None
        zone = int((lon + 180.0) // 6.0) % 60 + 1
        return MapCRS(epsg=(32600 if lat >= 0 else 32700) + zone)
    if not known:
        return None
    return MapCRS(origin_lat_deg=lat, origin_lon_deg=lon,
                  origin_h_m=float(h) if np.isfinite(h) else 0.0)


class Mapper:
    """The map builder: feed scans with :meth:`process`, read the map with :meth:`points`."""

    def __init__(self, config: MapBuildingConfig | None = None) -> None:
        self.config = config or MapBuildingConfig()
        self.map = VoxelHashMap(self.config.voxel_map)
        self.C = np.eye(4)
        self.P = np.diag([1e-6] * 3 + [1e-4] * 3)
        self.records: list[ScanRecord] = []
        self.outages: list[OutageRecord] = []
        self.path: list[tuple[int, np.ndarray]] = []
        self._T_hist: list[tuple[int, np.ndarray]] = []  # last two corrected poses
        self._target: RegistrationTarget | None = None
        self._target_centre = np.zeros(3)
        self._target_scan = -1
        self._n_scans = 0
        self._last_stamp: int | None = None
        self._last_coarse = -10**9
        self._gnss_ok_prev: bool | None = None
        self._C_at_loss: np.ndarray | None = None
        self._reacquired = False
        self._last_key_pos: np.ndarray | None = None
        self._gate_run: list | None = None  # clamped scans in a row (see _log_gate)
        self.planar_map = None
        if getattr(self.config.planes, "enabled", False) and OnlinePlanarMap is not None:
            if self.config.planes_worker:
                from lidar_registration.planes_worker import PlanarMapWorker

                self.planar_map = PlanarMapWorker(self.config.planes)
            else:
                self.planar_map = OnlinePlanarMap(self.config.planes)
        self.distance_m = 0.0
        self._first_prior_ns: int | None = None
        self._started = False
        self._cov_wait: np.ndarray | None = None  # prior covariance while waiting

    @property
    def planes_version(self) -> int:
        """Planar-map updates applied (the node republishes the planes on change)."""
        return self.planar_map.steps if self.planar_map is not None else 0

    def close(self) -> None:
        """Release the planar map's worker process, if any (the map stays readable)."""
        self._log_gate(None, None, self.config.max_correction_sigma)
        if self.planar_map is not None and hasattr(self.planar_map, "close"):
            self.planar_map.close()

    def _log_gate(self, stamp_ns: int | None, sigma: float | None, gate: float) -> None:
        """Say when the map/GNSS correction is clamped to its gate: the first scan of a
        run of clamped scans at once, the run as one line when it ends (a scan not
        clamped, or :meth:`close`), not one warning per scan (the record of every scan
        has ``gated``; the summary counts them)."""
        run = self._gate_run
        if sigma is not None:
            if run is None:
                _log.warning("map/GNSS disagreement %.1f sigma: correction clamped to the "
                             "%.0f-sigma gate", sigma, gate)
                self._gate_run = [stamp_ns, stamp_ns, 1, sigma]
            else:
                run[1], run[2], run[3] = stamp_ns, run[2] + 1, max(run[3], sigma)
            return
        if run is not None:
            self._gate_run = None
            if run[2] > 1:
                _log.warning("map/GNSS disagreement: %d scans in a row clamped to the "
                             "%.0f-sigma gate over %.1f s (up to %.1f sigma)", run[2], gate,
                             (run[1] - run[0]) * 1e-9, run[3])

    # ------------------------------------------------------------------ helpers
    def _predict_cv(self, stamp_ns: int) -> np.ndarray | None:
        """Constant-velocity prediction of the corrected T_map_base."""
        if len(self._T_hist) < 2:
            return self._T_hist[-1][1].copy() if self._T_hist else None
        (t1, T1), (t2, T2) = self._T_hist[-2], self._T_hist[-1]
        if t2 == t1:
            return T2.copy()
        rel = invert_T(T1) @ T2
        f = (stamp_ns - t2) / (t2 - t1)
        return T2 @ se3_exp(f * se3_log(rel))

    def _velocity_rel(self) -> np.ndarray | None:
        """Relative motion over the last scan interval (T_prev^-1 T_last)."""
        if len(self._T_hist) < 2:
            return None
        return invert_T(self._T_hist[-2][1]) @ self._T_hist[-1][1]

    def _rebuild_target(self, centre: np.ndarray) -> None:
        cfg = self.config
        local = self.map.local_map(centre, cfg.local_map_radius_m, max_per_voxel=2)
        local = downsample(local, cfg.target_voxel_m, finite=True)
        self._target_centre = centre.copy()
        self._target = RegistrationTarget(local - centre, cfg.registration)
        self._target_scan = self._n_scans

    def _need_target(self, centre: np.ndarray) -> bool:
        cfg = self.config
        if self._target is None:
            return True
        return (np.linalg.norm(centre - self._target_centre) > cfg.target_update_distance_m
                or self._n_scans - self._target_scan >= cfg.target_update_scans)

    # ------------------------------------------------------------------ main
    def process(self, stamp_ns: int, points: np.ndarray, T_map_base_prior: np.ndarray | None
                = None, cov6_prior: np.ndarray | None = None,
                point_fractions: np.ndarray | None = None,
                dynamic: np.ndarray | None = None, finite: bool = False) -> ScanRecord:
        """Register one scan, update the map, return its quality record.

        ``points``: (N, 3) in the prior's frame (the map frame for georeferenced clouds),
        NaN rows allowed; or in the sensor frame when ``T_map_base_prior`` is None.
        ``cov6_prior``: ROS-ordered 6x6 pose covariance of the prior (None: GNSS lost).
        ``point_fractions``: per-point sweep fraction in [0, 1] (sensor-frame input only),
        used for the constant-velocity deskew. ``dynamic``: points not to be mapped.
        ``finite``: the caller guarantees there are no NaN rows (saves a pass). Any (N, 3)
        layout; the transpose of a (3, N) array (as the node reads clouds) is the fastest.
        """
        t_start = time.perf_counter()
        cfg = self.config
        pts = np.asarray(points, float).reshape(-1, 3)
        if not finite or dynamic is not None or point_fractions is not None:
            ok = finite_rows(pts)
            if dynamic is not None:
                ok &= ~np.asarray(dynamic, bool)
            if not ok.all():
                pts = np.compress(ok, pts, axis=0)  # ~5x faster than pts[ok]
            if point_fractions is not None:
                point_fractions = np.asarray(point_fractions, float)[ok]
        have_prior = T_map_base_prior is not None
        T_prior = np.asarray(T_map_base_prior, float) if have_prior else np.eye(4)
        p0 = T_prior[:3, 3].copy()
        gnss_sigma = float("inf")
        S_g = None
        if have_prior and cov6_prior is not None:
            S_g = ros_cov_to_rt(cov6_prior)
            if np.all(np.isfinite(S_g)):
                gnss_sigma = float(np.sqrt(max(np.linalg.eigvalsh(S_g[3:, 3:])[-1], 0.0)))
            else:
                S_g = None
        gnss_ok = S_g is not None and gnss_sigma <= cfg.gnss_lost_sigma_m
        dt_s = 0.1 if self._last_stamp is None else max((stamp_ns - self._last_stamp) * 1e-9,
                                                        1e-3)
        rec = ScanRecord(stamp_ns=int(stamp_ns), mode="init", n_points=len(pts),
                         gnss_sigma_m=gnss_sigma)
        if not self._started:
            if self._wait_for_start(stamp_ns, have_prior, S_g):
                rec.mode = "waiting"
                rec.T_map_base = T_prior.copy()
                rec.time_ms = (time.perf_counter() - t_start) * 1e3
                self.records.append(rec)
                return rec
            self._start(S_g)
        self._track_outage(stamp_ns, gnss_ok)

        # 1. prediction of C
        # constant velocity without a prior, in an outage, and on the first scan after one
        # (the georeferenced pose jumps back to GNSS there: the map keeps the LiDAR pose)
        use_cv = (not have_prior) or self._reacquired or (
            not gnss_ok and cfg.outage_prior == "constant_velocity")
        C_pred = self.C.copy()
        # the constant-velocity prediction: the prior in outages, ICP's start otherwise
        T_cv = self._predict_cv(stamp_ns) \
            if use_cv or cfg.icp_init == "constant_velocity" else None
        if use_cv and T_cv is not None:
            C_pred = _Tr(-p0) @ T_cv @ invert_T(T_prior) @ _Tr(p0)
        if (not have_prior) and cfg.deskew and point_fractions is not None:
            rel = self._velocity_rel()
            if rel is not None and len(pts):
                # points at sweep fraction f were measured (1 - f) of a scan interval
                # before the end: move them by that fraction of the motion (backwards)
                pts = se3_fraction_apply(rel, point_fractions - 1.0, pts)

        # range filter relative to the sensor (prior) position; centred coordinates
        src = _centred_in_range(pts, p0, cfg.min_range_m, cfg.max_range_m)

        C_new = C_pred
        W_prior = np.diag([np.deg2rad(cfg.prior_step_sigma_deg) ** -2] * 3
                          + [cfg.prior_step_sigma_m ** -2] * 3)
        if self.map.n_points > 0 and len(src) > 0:  # (a running count: cheap)
            T_pred_abs = _Tr(p0) @ C_pred @ _Tr(-p0) @ T_prior
            centre = T_pred_abs[:3, 3]
            if self._need_target(centre):
                self._rebuild_target(centre)
            src_ds = downsample(src, cfg.registration.source_voxel_m, finite=True)
            C_init = C_pred
            if not use_cv and cfg.icp_init == "constant_velocity":
                # ICP starts from the LiDAR's own constant-velocity prediction: the
                # georeferenced increment carries the GNSS fix-to-fix jumps (decimetres
                # with SPS), enough to drop the ground out of the robust kernel; it stays
                # the prior the ICP step is fused with
                if T_cv is not None and len(self._T_hist) >= 2:
                    C_init = _Tr(-p0) @ T_cv @ invert_T(T_prior) @ _Tr(p0)
            T_init = _Tr(p0 - self._target_centre) @ C_init
            res = icp(src_ds, self._target, T_init, cfg.registration, downsampled=True,
                      quality=(cfg.registration.quality_indexes
                               and self._n_scans % cfg.quality_every_scans == 0))
            rec.fitness, rec.inlier_rmse_m = res.fitness, res.inlier_rmse_m
            rec.n_inliers = res.n_inliers
            rec.q_a_m, rec.q_r_rad, rec.quality_regime = res.q_a_m, res.q_r_rad, \
                res.quality_regime
            rec.degenerate = res.degeneracy.degenerate
            rec.min_eig_translation = res.degeneracy.min_eig_translation
            ok = res.converged and res.fitness >= cfg.min_fitness
            if not ok and cfg.coarse_enabled and (self._n_scans - self._last_coarse
                                                  >= cfg.coarse_every_scans):
                self._last_coarse = self._n_scans
                cres = coarse_register(src, self._target.points, cfg.registration)
                if cres.refined is not None and cres.refined.fitness >= cfg.min_fitness:
                    res, ok = cres.refined, True
                    rec.mode = "coarse"
                    rec.fitness, rec.inlier_rmse_m = res.fitness, res.inlier_rmse_m
                    rec.q_a_m, rec.q_r_rad, rec.quality_regime = res.q_a_m, res.q_r_rad, \
                        res.quality_regime
            if ok:
                C_icp = _Tr(self._target_centre - p0) @ res.T
                d_icp = _vec(C_icp @ invert_T(C_pred))
                s2 = max(res.inlier_rmse_m, cfg.icp_sigma_floor_m) ** 2
                if use_cv:
                    # constant-velocity prior: weaker, and none before two poses exist;
                    # ICP keeps its full information (a weak direction is still ICP's)
                    W = res.hessian / s2
                    Wp = W_prior * (cfg.prior_step_sigma_m / cfg.cv_step_sigma_m) ** 2 \
                        if len(self._T_hist) >= 2 else np.zeros((6, 6))
                else:
                    # georeferenced prior: degenerate directions keep the prior
                    H = res.degeneracy.constrained_hessian
                    W = (res.hessian if H is None else H) / s2
                    Wp = W_prior
                if rec.mode == "coarse":
                    d = d_icp  # no prior to speak of
                else:
                    d = np.linalg.lstsq(Wp + W, W @ d_icp, rcond=None)[0]
                C_new = _mat(d) @ C_pred
                rec.icp_step_m = float(np.linalg.norm(d[3:]))
                rec.accepted = True
                if rec.mode != "coarse":
                    rec.mode = "gnss" if gnss_ok else "lidar_odometry"
            else:
                rec.mode = "prediction"
                _log.debug("scan %d: ICP rejected (fitness %.2f)", stamp_ns, res.fitness)

        # drift covariance growth with the distance driven
        T_tmp = _Tr(p0) @ C_new @ _Tr(-p0) @ T_prior
        step_dist = (float(np.linalg.norm(T_tmp[:3, 3] - self._T_hist[-1][1][:3, 3]))
                     if self._T_hist else 0.0)
        self.distance_m += step_dist
        if self.outages and self.outages[-1].end_ns is None:
            self.outages[-1].distance_m += step_dist
        q = np.array([np.deg2rad(cfg.drift_deg_per_metre)] * 3 + [cfg.drift_per_metre] * 3)
        self.P = self.P + np.diag((q * max(step_dist, 0.01)) ** 2)

        if self._reacquired:
            self._measure_drift(C_new)

        # 3. GNSS anchoring (rate-limited Kalman pull, gated by the covariance)
        if gnss_ok:
            x = _vec(C_new)
            # correlated GNSS errors: one independent fix per correlation time, a time
            # that scales with the GNSS sigma (a cm-level RTK fix is worth following
            # closely; a metre-level SPS wander is not)
            tau = cfg.gnss_correlation_time_s * min(1.0, gnss_sigma
                                                    / cfg.gnss_correlation_sigma_m)
            S_eff = S_g * max(1.0, tau / dt_s)
            K = self.P @ np.linalg.inv(self.P + S_eff)
            step_des = -K @ x
            step = step_des.copy()
            f = 1.0
            st = np.linalg.norm(step[3:])
            if st > cfg.reanchor_step_m:
                f = min(f, cfg.reanchor_step_m / st)
            sr = np.linalg.norm(step[:3])
            lim_r = np.deg2rad(cfg.reanchor_step_deg)
            if sr > lim_r:
                f = min(f, lim_r / sr)
            step *= f
            x_new = x + step
            # only the applied fraction of the GNSS update is information gained
            self.P = (np.eye(6) - f * K) @ self.P
            # the correction is bounded by the covariance: a hard 6-DoF Mahalanobis gate
            # (attitude and position) with the GNSS/INS covariance plus the mapper's own
            # drift covariance
            G = S_g + self.P
            m2 = float(x_new @ np.linalg.solve(G, x_new))
            gate = cfg.max_correction_sigma
            if m2 > gate ** 2:
                x_new *= gate / np.sqrt(m2)
                rec.gated = True
            self._log_gate(stamp_ns, float(np.sqrt(m2)) if rec.gated else None, gate)
            C_new = _mat(x_new)
            rec.anchor_step_m = float(np.linalg.norm(step[3:]))
        self.C = C_new
        if rec.mode == "init" and self.map.n_points > 0:
            rec.mode = "gnss" if gnss_ok else "lidar_odometry"

        # 4. map update
        T_corr = _Tr(p0) @ self.C @ _Tr(-p0)
        T_map_base = T_corr @ T_prior
        # the kept points are src + p0 (finite): M (src + p0) = R src + (R p0 + t)
        M = T_corr if have_prior else T_map_base
        pts_map = _rigid_apply(M[:3, :3], M[:3, :3] @ p0 + M[:3, 3], src)
        self.map.insert(pts_map, tag=self._n_scans, finite=True)
        pos = T_map_base[:3, 3]
        keyframe = (self._last_key_pos is None
                    or np.linalg.norm(pos - self._last_key_pos) >= cfg.keyframe_distance_m)
        if keyframe:
            self._last_key_pos = pos.copy()
            if len(self.path) < cfg.max_path_poses:
                self.path.append((int(stamp_ns), T_map_base.copy()))
            # (row-major for the planar map: its row-wise passes are slower on the
            # column-major transform result)
            if self.planar_map is not None and len(pts_map):
                self.planar_map.update(np.ascontiguousarray(pts_map), pos)
        self._T_hist = (self._T_hist + [(int(stamp_ns), T_map_base.copy())])[-2:]
        self._n_scans += 1
        self._last_stamp = int(stamp_ns)
        rec.keyframe = keyframe
        rec.correction_m = float(np.linalg.norm(self.C[:3, 3]))
        rec.correction_deg = float(np.rad2deg(np.linalg.norm(_vec(self.C)[:3])))
        rec.drift_sigma_m = float(np.sqrt(np.trace(self.P[3:, 3:])))
        rec.T_map_base = T_map_base
        rec.time_ms = (time.perf_counter() - t_start) * 1e3
        self.records.append(rec)
        return rec

    def _wait_for_start(self, stamp_ns: int, have_prior: bool, S_g: np.ndarray | None
                        ) -> bool:
        """True while the map should not start yet: the prior's attitude not converged.

        A map begun on the GNSS/INS's first, still aligning, heading (degrees off) keeps
        that heading, since LiDAR holds the map together; when the filter's attitude later
        converges to a tight covariance, the map and GNSS disagree by many sigma. So the
        map starts when the prior's largest attitude sigma is at most
        ``start_attitude_sigma_deg``, or ``start_max_wait_s`` after the first prior,
        or at once with no prior or no covariance (nothing to wait for).
        """
        cfg = self.config
        if not have_prior or S_g is None:
            return False
        if self._first_prior_ns is None:
            self._first_prior_ns = int(stamp_ns)
        self._cov_wait = rt_cov_to_ros(S_g)
        sig_deg = float(np.rad2deg(np.sqrt(max(np.linalg.eigvalsh(S_g[:3, :3])[-1], 0.0))))
        if sig_deg <= cfg.start_attitude_sigma_deg:
            return False
        if (stamp_ns - self._first_prior_ns) * 1e-9 >= cfg.start_max_wait_s:
            _log.warning("prior attitude sigma %.2f deg after %.0f s: map started anyway",
                         sig_deg, cfg.start_max_wait_s)
            return False
        return True

    def _start(self, S_g: np.ndarray | None) -> None:
        """First mapped scan: the map frame is as uncertain as this scan's prior.

        ``P`` starts at the prior's covariance (plus the small initial drift covariance):
        the covariance gate allows for the pose the map was started on, and the GNSS/INS
        pulls it in at the rate its correlation time allows.
        """
        self._started = True
        self._cov_wait = None
        if S_g is not None:
            self.P = self.P + S_g

    def _track_outage(self, stamp_ns: int, gnss_ok: bool) -> None:
        """Open / close GNSS-outage records; drift is measured at reacquisition."""
        if self._gnss_ok_prev is None:
            if not gnss_ok:
                self.outages.append(OutageRecord(start_ns=int(stamp_ns)))
                self._C_at_loss = None  # no GNSS from the start: nothing to compare
        elif self._gnss_ok_prev and not gnss_ok:
            self.outages.append(OutageRecord(start_ns=int(stamp_ns)))
            self._C_at_loss = self.C.copy()
        elif not self._gnss_ok_prev and gnss_ok and self.outages:
            self.outages[-1].end_ns = int(stamp_ns)
            self._reacquired = True  # drift measured after this scan's ICP
        self._gnss_ok_prev = gnss_ok

    def _measure_drift(self, C_icp: np.ndarray) -> None:
        """At reacquisition: the LiDAR-carried pose vs the GNSS pose, per metre driven.

        ``C_icp`` (the first reacquired scan registered to the map, before any GNSS pull)
        is where the map says the vehicle is relative to GNSS; compared with the
        correction held when GNSS was lost, the difference is the drift accumulated by
        LiDAR odometry over the outage (plus the change of the GNSS error itself).
        """
        o = self.outages[-1]
        self._reacquired = False
        if self._C_at_loss is not None and o.distance_m > 0:
            o.drift_m = float(np.linalg.norm(C_icp[:3, 3] - self._C_at_loss[:3, 3]))
            o.drift_percent = 100.0 * o.drift_m / o.distance_m
        _log.info("GNSS reacquired after %.0f m: drift %s m", o.distance_m, o.drift_m)

    # ------------------------------------------------------------------ outputs
    def points(self) -> np.ndarray:
        """All map points (map frame)."""
        return self.map.points()

    def covariance_ros(self) -> np.ndarray:
        """Current 6x6 pose covariance (ROS order) of the mapped pose (the prior's while
        the map waits for its start)."""
        if not self._started and self._cov_wait is not None:
            return self._cov_wait.copy()
        return rt_cov_to_ros(self.P)

    def summary(self) -> dict:
        """Aggregate figures for reports."""
        recs = self.records
        acc = [r for r in recs if r.accepted]
        modes = {m: sum(r.mode == m for r in recs) for m in MODES}

        def _mean(vals):
            vals = [v for v in vals if np.isfinite(v)]
            return float(np.mean(vals)) if vals else None

        return {
            "scans": len(recs),
            "accepted": len(acc),
            "modes": modes,
            "degenerate_scans": sum(r.degenerate for r in recs),
            "gated_scans": sum(r.gated for r in recs),
            "mean_fitness": _mean([r.fitness for r in acc]),
            "mean_inlier_rmse_m": _mean([r.inlier_rmse_m for r in acc]),
            "max_correction_m": max((r.correction_m for r in recs), default=0.0),
            "mean_time_ms": _mean([r.time_ms for r in recs]),
            "distance_m": self.distance_m,
            "map_points": self.map.n_points,
            "map_voxels": self.map.n_voxels,
            "map_bytes": self.map.nbytes,
            "outages": [dataclasses.asdict(o) for o in self.outages],
            "planes": (len(self.planar_map.planes) if self.planar_map is not None else None),
        }
