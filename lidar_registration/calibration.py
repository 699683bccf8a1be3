"""Lever-arm / boresight / clock-offset calibration from control points (least squares).

Each observation is a control point seen in a scan: its LiDAR-frame position ``p_L``
(e.g. the centroid of the target's returns), the LiDAR-clock time ``t`` of the
observation and the surveyed map position ``p_map`` of the same point. The
georeferencing equation::

    p_map = t_nav(t + dt) + R_nav(t + dt) (R_bore(w, f, k) p_L + a_lever)

is adjusted for ``a_lever`` (3), the boresight angles (3, ``R_bore =
Rotation.from_euler("xyz", rpy)``) and optionally the clock offset ``dt`` (observable
only while moving) by ``scipy.optimize.least_squares``. The formal covariance is
``s0^2 (J^T J)^-1`` at the solution with ``s0^2 = sum(r^2) / (m - n)`` (a posteriori
variance factor), from which each parameter's sigma is reported together with the
residuals. Several static scenes at different headings decorrelate lever arm and
boresight (Talaya et al.); a single pose cannot separate them from the trajectory error.

Plane observations (:class:`PlaneObservations`, a plate target's returns, each point with
the surveyed plane of its plate) give one point-to-plane equation per return::

    n_map . (p_map(p_L, t) - c_map) = 0

so every return of every scan counts, with no centroid bias (the rings and columns sample a
plate at fixed places; its centroid is not its centre). They fix the calibration where the
plate normals differ in direction (plates tilted up / down and turned left / right of the
line of sight); the equations of both kinds are weighted by ``1 / sigma``. After a first
adjustment, plane points with residuals beyond ``reject_k`` times their RMS, or further
than half the plate diagonal from the plate centre in the plane, are rejected (neighbouring
bright returns inside the gate) and the adjustment is repeated once.

The trajectory's own pose error at each static scene is seen by the targets like a mounting
error. ``scene_poses=True`` adjusts it as a random effect (6 pose parameters per scene with
the trajectory's sigma as prior), so a scene's position error is not fitted by turning the
boresight; what all scenes of one drive share (the filter's tilt / heading error) cannot be
separated from the mounting by any adjustment of that drive: :func:`combine_sessions`
averages independent calibration drives with a consistency test.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from lidar_registration.georeference import CalibrationConfig
from lidar_registration.se3 import PoseTrajectory

__all__ = ["CalibrationResult", "ControlObservations", "PlaneObservations", "calibrate",
           "combine_sessions"]

log = logging.getLogger(__name__)


@dataclass
class ControlObservations:
    """``stamps_ns`` (M,) LiDAR clock, ``points_lidar`` (M, 3), ``points_map`` (M, 3),
    ``target_ids`` (M,) (for reporting), optional ``normals_map`` (M, 3).

    Where an observation has a finite ``normals_map`` row (a plate target whose surveyed
    centre and normal are known, observed as the centroid of its returns), only two
    components of its residual are used: along the plate normal and along the plate's
    horizontal in-plane axis. The third (the plate's in-plane "up" axis) is dropped: a
    scanner's rings sample a plate at a few fixed heights, so the centroid of the returns
    is not the plate centre in that direction. Rows of NaN use all three components.
    """

    stamps_ns: np.ndarray
    points_lidar: np.ndarray
    points_map: np.ndarray
    target_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    normals_map: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, np.int64).reshape(-1)
        self.points_lidar = np.asarray(self.points_lidar, float).reshape(-1, 3)
        self.points_map = np.asarray(self.points_map, float).reshape(-1, 3)
        m = len(self.stamps_ns)
        if len(self.points_lidar) != m or len(self.points_map) != m:
            raise ValueError("control observations: stamps / points_lidar / points_map sizes")
        if len(self.target_ids) != m:
            self.target_ids = np.arange(m)
        if self.normals_map is not None:
            self.normals_map = np.asarray(self.normals_map, float).reshape(-1, 3)
            if len(self.normals_map) != m:
                raise ValueError("control observations: normals_map size")

    def residual_basis(self) -> np.ndarray:
        """(M, 3, 3) rows onto which each residual is projected (zero rows: unused)."""
        m = len(self.stamps_ns)
        W = np.tile(np.eye(3), (m, 1, 1))
        if self.normals_map is None:
            return W
        n = self.normals_map
        ok = np.isfinite(n).all(axis=1) & (np.linalg.norm(n, axis=1) > 0)
        if not ok.any():
            return W
        nn = n[ok] / np.linalg.norm(n[ok], axis=1, keepdims=True)
        side = np.cross([0.0, 0.0, 1.0], nn)
        horiz = np.linalg.norm(side, axis=1) > 0.3            # else: a lying plate
        side[horiz] /= np.linalg.norm(side[horiz], axis=1, keepdims=True)
        side[~horiz] = 0.0
        Wk = np.zeros((len(nn), 3, 3))
        Wk[:, 0] = nn
        Wk[:, 1] = side
        W[ok] = Wk
        return W

    @property
    def n_equations(self) -> int:
        """Number of used residual components."""
        return int(np.count_nonzero(np.abs(self.residual_basis()).sum(axis=2) > 0))

    @classmethod
    def from_json(cls, doc: dict) -> ControlObservations:
        """From the simulator's ``control_points.json`` (or the same structure).

        ``targets: [{id, center_enu}]``, ``observations: [{stamp_ns, target_id, p_lidar |
        centroid_lidar_true, [p_map | centroid_enu_true]}]``: an observation's map position
        is its own ``p_map`` / ``centroid_enu_true`` when given (the surveyed position of
        the observed point), else the target centre.
        """
        centers = {int(t["id"]): t for t in doc.get("targets", [])}
        st, pl, pm, ids, nrm = [], [], [], [], []
        for ob in doc.get("observations", []):
            tgt = centers.get(int(ob.get("target_id", -1)), {})
            if "p_lidar" in ob:         # measured in the scan: pair with the surveyed target
                p_l = ob["p_lidar"]
                p_m = ob.get("p_map", tgt.get("center_enu"))
                n = ob.get("normal_map", tgt.get("normal_enu")) if "p_map" not in ob \
                    else ob.get("normal_map")
            else:                       # the simulator's exact centroids (a check only)
                p_l = ob.get("centroid_lidar_true")
                p_m = ob.get("centroid_enu_true")
                n = None
            if p_l is None or p_m is None:
                continue
            st.append(int(ob["stamp_ns"]))
            pl.append(p_l)
            pm.append(p_m)
            ids.append(int(ob.get("target_id", -1)))
            nrm.append(n if n is not None else [np.nan] * 3)
        normals = np.asarray(nrm, float).reshape(-1, 3)
        return cls(np.asarray(st, np.int64), np.asarray(pl, float).reshape(-1, 3),
                   np.asarray(pm, float).reshape(-1, 3), np.asarray(ids, int),
                   normals if np.isfinite(normals).any() else None)


@dataclass
class PlaneObservations:
    """Returns on surveyed plane targets: ``stamps_ns`` (P,) LiDAR clock of each point's
    scan, ``points_lidar`` (P, 3), the plane of its target ``centers_map`` / ``normals_map``
    (P, 3), ``target_ids`` (P,), ``sigma_m`` (P,) a-priori range sigma of a return (its
    point-to-plane sigma is ``sigma_m * |cos(incidence)|``, at least 0.3 ``sigma_m``),
    ``half_extent_m`` (P,) half the plate diagonal (0: no extent check)."""

    stamps_ns: np.ndarray
    points_lidar: np.ndarray
    centers_map: np.ndarray
    normals_map: np.ndarray
    target_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    sigma_m: np.ndarray | float = 0.015
    half_extent_m: np.ndarray | float = 0.0

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, np.int64).reshape(-1)
        m = len(self.stamps_ns)
        self.points_lidar = np.asarray(self.points_lidar, float).reshape(-1, 3)
        self.centers_map = np.asarray(self.centers_map, float).reshape(-1, 3)
        n = np.asarray(self.normals_map, float).reshape(-1, 3)
        if len(self.points_lidar) != m or len(self.centers_map) != m or len(n) != m:
            raise ValueError("plane observations: stamps / points / centres / normals sizes")
        norm = np.linalg.norm(n, axis=1)
        if m and not (np.isfinite(n).all() and (norm > 0).all()):
            raise ValueError("plane observations: normals must be finite and non-zero")
        self.normals_map = n / np.where(norm > 0, norm, 1.0)[:, None]
        self.target_ids = np.asarray(self.target_ids, int).reshape(-1)
        if len(self.target_ids) != m:
            self.target_ids = np.full(m, -1)
        self.sigma_m = np.broadcast_to(np.asarray(self.sigma_m, float), (m,)).copy()
        if m and not (np.isfinite(self.sigma_m).all() and (self.sigma_m > 0).all()):
            raise ValueError("plane observations: sigma_m must be > 0")
        self.half_extent_m = np.broadcast_to(np.asarray(self.half_extent_m, float),
                                             (m,)).copy()

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def subset(self, keep: np.ndarray) -> PlaneObservations:
        """The observations where ``keep`` is true."""
        return PlaneObservations(self.stamps_ns[keep], self.points_lidar[keep],
                                 self.centers_map[keep], self.normals_map[keep],
                                 self.target_ids[keep], self.sigma_m[keep],
                                 self.half_extent_m[keep])

    @classmethod
    def from_json(cls, doc: dict, sigma_m: float = 0.015) -> PlaneObservations:
        """From ``plane_observations: [{stamp_ns, target_id, points_lidar: [[x, y, z]..]}]``
        with the surveyed ``targets: [{id, center_enu, normal_enu, size_m}]``."""
        targets = {int(t["id"]): t for t in doc.get("targets", [])}
        st, pl, cm, nm, ids, ext = [], [], [], [], [], []
        for ob in doc.get("plane_observations", []):
            t = targets.get(int(ob.get("target_id", -1)))
            pts = np.asarray(ob.get("points_lidar", []), float).reshape(-1, 3)
            if t is None or "normal_enu" not in t or not len(pts):
                continue
            k = len(pts)
            st.append(np.full(k, int(ob["stamp_ns"]), np.int64))
            pl.append(pts)
            cm.append(np.tile(np.asarray(t["center_enu"], float), (k, 1)))
            nm.append(np.tile(np.asarray(t["normal_enu"], float), (k, 1)))
            ids.append(np.full(k, int(t["id"])))
            ext.append(np.full(k, float(t.get("size_m", 0.0)) / math.sqrt(2.0)))
        if not st:
            return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                       np.zeros((0, 3)), np.zeros(0, int), sigma_m, 0.0)
        return cls(np.concatenate(st), np.concatenate(pl), np.concatenate(cm),
                   np.concatenate(nm), np.concatenate(ids), sigma_m, np.concatenate(ext))


@dataclass
class CalibrationResult:
    """Adjusted calibration, formal sigmas, residuals and the adjustment statistics."""

    calibration: CalibrationConfig
    sigma: dict
    residuals_m: np.ndarray           # (M, 3) observed - adjusted, in the residual basis
    rms_m: float                      # RMS over the used residual components
    s0: float
    n_observations: int
    n_parameters: int
    correlation: np.ndarray
    success: bool
    message: str
    target_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    #: plane observations: per target id, [used points, rejected points, rms residual (m)]
    plane_residuals: dict = field(default_factory=dict)
    n_plane_points: int = 0
    #: with scene_poses: per scene, the adjusted trajectory pose correction in the scene's
    #: base frame [dx, dy, dz (m), about x, y, z (deg)] (``t + R dp``, ``R Exp(dtheta)``)
    scene_corrections: np.ndarray | None = None

    def _sig6(self) -> np.ndarray:
        return np.r_[np.asarray(self.sigma["lever_arm_m"], float),
                     np.asarray(self.sigma["boresight_rpy_deg"], float)]

    def as_yaml_dict(self) -> dict:
        """The calibration YAML (DEVELOPING.md keys) plus an ``adjustment`` section."""
        d = self.calibration.as_dict()
        res = self.residuals_m
        d["adjustment"] = {
            "sigma": {k: [float(x) for x in v] if isinstance(v, (list, np.ndarray))
                      else float(v) for k, v in self.sigma.items()},
            "residual_rms_m": float(self.rms_m),
            "residual_axes": "per observation: [E, N, U] (point targets) or [normal, "
                             "horizontal in-plane, 0 = unused] (plate targets)",
            "residual_max_m": float(np.linalg.norm(res, axis=1).max()) if len(res) else 0.0,
            # with plane points the residuals are weighted by 1/sigma: s0 is then the
            # unit-less a-posteriori factor (1 = the a-priori sigmas were right)
            ("a_posteriori_sigma0" if self.n_plane_points else "a_posteriori_sigma0_m"):
                float(self.s0),
            "observations": int(self.n_observations),
            "plane_points": int(self.n_plane_points),
            "parameters": int(self.n_parameters),
            "converged": bool(self.success),
            # lever arm x, y, z (m), boresight roll, pitch, yaw (deg): total covariance
            # (what `calibrate --combine` weights independent sessions with)
            "covariance_lever_m_boresight_deg": [
                [float(v) for v in row] for row in (self.correlation[:6, :6] * np.outer(
                    self._sig6(), self._sig6()))],
            "target_ids": [int(i) for i in self.target_ids],
            "residuals_m": [[round(float(x), 5) for x in r] for r in res],
        }
        if self.scene_corrections is not None:
            d["adjustment"]["scene_pose_corrections"] = {
                "columns": "per scene, base frame: dx, dy, dz (m), about x, y, z (deg)",
                **{k: [round(float(v), 6) for v in row]
                   for k, row in enumerate(self.scene_corrections)}}
        if self.plane_residuals:
            d["adjustment"]["plane_targets"] = {
                "columns": "target id: [points used, points rejected, rms point-to-plane (m)]",
                **{int(k): [int(v[0]), int(v[1]), round(float(v[2]), 5)]
                   for k, v in sorted(self.plane_residuals.items())}}
        return d


def _map_points(params: np.ndarray, stamps_ns: np.ndarray, points_lidar: np.ndarray,
                traj: PoseTrajectory, with_clock: bool, clock0: float,
                scene_pose: tuple | None = None) -> np.ndarray:
    """Georeferenced points; ``scene_pose`` = (scene index per point (P,), corrections
    (S, 6): map-frame position (m) and attitude (rad) of each scene's trajectory pose,
    ``t -> t + dp``, ``R -> Exp(dtheta) R``)."""
    lever = params[0:3]
    R_bore = Rotation.from_euler("xyz", params[3:6], degrees=True)
    dt = params[6] if with_clock else clock0
    t = stamps_ns + np.int64(round(dt * 1e9))
    # one pose per distinct stamp (plane points share their scan's stamp)
    t_u, inv = np.unique(t, return_inverse=True)
    rot, trans, _ = traj.interpolate(t_u)
    q = R_bore.apply(points_lidar) + lever
    p = trans[inv] + rot[inv].apply(q) if len(t_u) < len(t) else trans + rot.apply(q)
    if scene_pose is None:
        return p
    sc, corr = scene_pose
    # p = t + dp + Exp(dtheta) R q = p + dp + (Exp(dtheta) - I)(p - t)
    rel = p - (trans[inv] if len(t_u) < len(t) else trans)
    d_rot = Rotation.from_rotvec(corr[:, 3:6])
    out = p + corr[sc, 0:3]
    for k in range(len(corr)):                       # a few scenes: one rotation each
        sel = sc == k
        out[sel] += d_rot[k].apply(rel[sel]) - rel[sel]
    return out


def _plane_sigma(x, planes, traj, with_clock, clock0) -> np.ndarray:
    """Per-equation sigma: the range noise seen along the plate normal."""
    ray = _map_points(x, planes.stamps_ns, planes.points_lidar, traj, with_clock, clock0) - \
        _map_points(x, planes.stamps_ns, np.zeros_like(planes.points_lidar), traj, with_clock,
                    clock0)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
    cos_i = np.abs(np.einsum("ij,ij->i", ray, planes.normals_map))
    return planes.sigma_m * np.maximum(cos_i, 0.3)


def _plane_residuals(x, planes, traj, with_clock, clock0, scene_pose=None) -> np.ndarray:
    p = _map_points(x, planes.stamps_ns, planes.points_lidar, traj, with_clock, clock0,
                    scene_pose)
    return np.einsum("ij,ij->i", planes.normals_map, p - planes.centers_map)


def _scene_of(stamps_ns: np.ndarray, gap_ns: int = 1_000_000_000) -> np.ndarray:
    """Scene index of each stamp: stamps more than ``gap_ns`` apart start a new scene."""
    u, inv = np.unique(stamps_ns, return_inverse=True)
    return np.r_[0, np.cumsum(np.diff(u) > gap_ns)][inv] if len(u) else inv


def _pose_jacobian(x, obs, W, planes, traj, with_clock, clock0,
                   sig_pl) -> tuple[np.ndarray, np.ndarray]:
    """d(weighted residual) / d(pose error of the observation's scan): (rows, 6) for a
    map-frame position error and a map-frame attitude error (rad, about east, north, up:
    ``R -> exp(dtheta) R``), and the rows' stamps (rows ordered as in the adjustment)."""
    lever = x[0:3]
    R_bore = Rotation.from_euler("xyz", x[3:6], degrees=True)
    dt = x[6] if with_clock else clock0
    rows, stamps = [], []
    for st, pl, E in ((obs.stamps_ns, obs.points_lidar, W),
                      (planes.stamps_ns, planes.points_lidar,
                       (planes.normals_map / sig_pl[:, None])[:, None, :])):
        if not len(st):
            continue
        rot, _, _ = traj.interpolate(st + np.int64(round(dt * 1e9)))
        Rq = rot.apply(R_bore.apply(pl) + lever)           # lever arm + point, map frame
        # r = e . (t + exp(dtheta) R q - ...):  dr/dt = e,  dr/dtheta = (R q) x e
        rows.append(np.hstack([E.reshape(-1, 3), np.cross(Rq[:, None, :], E).reshape(-1, 3)]))
        stamps.append(np.repeat(st, E.shape[1]))
    return np.vstack(rows), np.concatenate(stamps)


def _scene_sigma(pose_sigma, stamps_ns: np.ndarray) -> np.ndarray:
    """(6,) prior sigma [m, m, m, rad, rad, rad] of one scene (observations ``stamps_ns``)."""
    sd = np.asarray(pose_sigma(int(np.mean(stamps_ns))) if callable(pose_sigma)
                    else pose_sigma, float).reshape(6)
    return np.r_[sd[:3], np.radians(sd[3:])]


def calibrate(obs: ControlObservations | None, trajectory: PoseTrajectory,
              initial: CalibrationConfig | None = None, estimate_clock_offset: bool = False,
              loss: str = "linear", planes: PlaneObservations | None = None,
              point_sigma_m: float = 1.0, reject_k: float = 4.0,
              pose_sigma=None, scene_poses: bool = False,
              pose_correlation=0.0) -> CalibrationResult:
    """Least-squares adjustment of lever arm and boresight (and clock offset).

    ``obs``: point / centroid control observations (or None); ``planes``: returns on
    surveyed plane targets (point-to-plane equations). ``point_sigma_m``: a-priori sigma of
    a point-observation residual component (only its ratio to the planes' ``sigma_m``
    matters; with one kind of observation the a-posteriori ``s0`` scales the covariance).
    ``trajectory``: ``T_map_base(t)`` on the true (GNSS) clock; ``initial``: the start
    (nominal) calibration, whose GNSS lever arm and odometer scale are passed through.
    ``pose_sigma``: the trajectory's own uncertainty at the control scenes, added to the
    formal covariance: ``(6,)`` [sigma E, N, U (m), attitude about E, N, U (deg)] for every
    scene, or a callable ``f(stamp_ns) -> (6,)`` evaluated at each scene's mean stamp. A scene (a
    run of observations less than 1 s apart: one static stop) is given one pose error,
    independent between scenes; its effect on the solution ``dx = -(J^T J)^-1 J^T J_pose
    dpose`` is propagated, so the sigmas say how well the calibration is known, not only
    how well the targets were measured (these errors pass 1:1 into the calibration:
    averaging needs several scenes).
    ``scene_poses`` (needs ``pose_sigma``): the scene pose errors as random effects: each
    scene gets a pose correction in its base frame (``t + R dp``, ``R Exp(dtheta)``: 6
    parameters) with the prior ``pose_sigma`` (given about E, N, U; rotated to the scene's
    base axes), adjusted together with the calibration. The targets then fix each scene's
    LiDAR pose, the correction takes what is the scene's own trajectory error, and the
    calibration is the prior-weighted mean of the scenes' mountings; a scene's position
    error no longer leaks into the boresight (nor its attitude error into the lever arm)
    through the misfit of one mounting to all scenes. The covariance is that of the joint
    adjustment (priors included), i.e. the total; ``targets_only_*`` keeps the poses fixed.
    ``pose_correlation`` (scalar or (6,) per component, 0 <= rho < 1; with ``scene_poses``):
    the correlation of one base-frame component between the scenes of the drive (the
    filter's accelerometer / gyro bias estimates carry the same tilt and heading error from
    stop to stop, fixed to the vehicle); the prior is then ``C[k, l] = sigma_k sigma_l (rho +
    (1 - rho) delta_kl)`` per component: the common part ``rho sigma^2`` is the same as a
    boresight error and does not average out over the scenes (only over repeated drives).
    Raises ``ValueError`` when there are fewer observation equations than parameters or
    observations fall outside the trajectory.
    """
    initial = initial or CalibrationConfig()
    if obs is None:
        obs = ControlObservations(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    if planes is None:
        planes = PlaneObservations(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                                   np.zeros((0, 3)))
    if not point_sigma_m > 0:
        raise ValueError("point_sigma_m must be > 0")
    if scene_poses and pose_sigma is None:
        raise ValueError("scene_poses needs pose_sigma (the prior of each scene's pose)")
    rho = np.broadcast_to(np.asarray(pose_correlation, float), (6,)).copy()
    if not (np.isfinite(rho).all() and (rho >= 0).all() and (rho < 1).all()):
        raise ValueError("pose_correlation must be in [0, 1)")
    n_par = 7 if estimate_clock_offset else 6
    m = len(obs.stamps_ns)
    W = obs.residual_basis() / point_sigma_m
    n_eq = obs.n_equations + len(planes)
    if n_eq <= n_par:
        raise ValueError(f"{m} control observations and {len(planes)} plane points give "
                         f"{n_eq} equations for {n_par} parameters: need more")
    off_ns = int(round(initial.lidar_clock_offset_s * 1e9))
    if not (trajectory.covers(obs.stamps_ns + off_ns).all()
            and trajectory.covers(planes.stamps_ns + off_ns).all()):
        raise ValueError("control observations outside the trajectory span")
    x0 = np.r_[np.asarray(initial.lever_arm_m, float),
               np.asarray(initial.boresight_rpy_deg, float)]
    if estimate_clock_offset:
        x0 = np.r_[x0, initial.lidar_clock_offset_s]
    clock0 = initial.lidar_clock_offset_s
    scale = np.r_[np.full(3, 0.01), np.full(3, 0.01)]
    if estimate_clock_offset:
        scale = np.r_[scale, 1e-3]

    def scenes(pl: PlaneObservations):
        """Scene index of each observation and plane point, (S, 6) prior sigmas about the
        base axes of each scene and (S, 3, 3) the scene's ``R_map_base``."""
        st = np.r_[obs.stamps_ns, pl.stamps_ns]
        sc = _scene_of(st)
        if not (scene_poses and len(sc)):
            return sc[:m], sc[m:], np.zeros((0, 6)), np.zeros((0, 3, 3))
        n_s = sc.max() + 1
        sd_map = np.array([_scene_sigma(pose_sigma, st[sc == k]) for k in range(n_s)])
        if not (np.isfinite(sd_map).all() and (sd_map > 0).all()):
            raise ValueError("scene_poses: the scene pose sigmas must be finite and > 0")
        t_mid = np.array([int(np.mean(st[sc == k])) for k in range(n_s)], np.int64) + off_ns
        Rs = trajectory.interpolate(t_mid)[0].as_matrix()
        # the map-frame sigmas (E, N, U) seen about the base axes: sqrt diag(R^T S R)
        sd = np.hstack([np.sqrt(np.einsum("kji,kj,kji->ki", Rs, sd_map[:, a:a + 3] ** 2, Rs))
                        for a in (0, 3)])
        return sc[:m], sc[m:], sd, Rs

    def prior_whitening(sd: np.ndarray) -> np.ndarray:
        """(6S, 6S) ``L^-1`` of the scene poses' prior covariance (scene-major order)."""
        n_s = len(sd)
        C = np.zeros((6 * n_s, 6 * n_s))
        for j in range(6):
            idx = 6 * np.arange(n_s) + j
            corr = np.full((n_s, n_s), rho[j])
            np.fill_diagonal(corr, 1.0)
            C[np.ix_(idx, idx)] = corr * np.outer(sd[:, j], sd[:, j])
        return np.linalg.inv(np.linalg.cholesky(C))

    def unpack(x, sc_o, sc_p, sd, Rs):
        """Calibration part, per-point (scene, map-frame correction) of obs and planes; the
        parameters are base-frame corrections (``t + R dp_b``, ``R Exp(dtheta_b)``)."""
        if not scene_poses:
            return x[:n_par], None, None
        c_b = x[n_par:].reshape(-1, 6)
        corr = np.hstack([np.einsum("kij,kj->ki", Rs, c_b[:, :3]),
                          np.einsum("kij,kj->ki", Rs, c_b[:, 3:])])
        return x[:n_par], (sc_o, corr), (sc_p, corr)

    def solve(pl: PlaneObservations, x_start: np.ndarray):
        sc_o, sc_p, sd, Rs = scenes(pl)
        if scene_poses and len(x_start) != n_par + sd.size:
            x_start = np.r_[x_start[:n_par], np.zeros(sd.size)]
        sig_pl = _plane_sigma(x_start[:n_par], pl, trajectory, estimate_clock_offset, clock0)
        Lw = prior_whitening(sd) if scene_poses else None

        def fun(x: np.ndarray) -> np.ndarray:
            xc, sp_o, sp_p = unpack(x, sc_o, sc_p, sd, Rs)
            parts = []
            if m:
                r = _map_points(xc, obs.stamps_ns, obs.points_lidar, trajectory,
                                estimate_clock_offset, clock0, sp_o) - obs.points_map
                parts.append(np.einsum("mij,mj->mi", W, r).ravel())
            if len(pl):
                parts.append(_plane_residuals(xc, pl, trajectory, estimate_clock_offset,
                                              clock0, sp_p) / sig_pl)
            if scene_poses:
                parts.append(Lw @ x[n_par:])               # the trajectory's prior
            return np.concatenate(parts)

        if not scene_poses:
            return (sc_o, sc_p, sd, Rs), sig_pl, least_squares(
                fun, x_start, x_scale=scale, loss=loss, method="trf", xtol=1e-12,
                ftol=1e-12, gtol=1e-12, diff_step=1e-7)
        # scene poses: the calibration columns by forward differences (as above), the
        # 6 S pose columns analytic (_pose_jacobian: e and (R q) x e per row, rotated to
        # the base-frame parameters) and the prior's whitening matrix; a numerical Jacobian
        # would cost 6 S more residual evaluations per iteration
        rows_sc = np.r_[np.repeat(sc_o, 3), sc_p]
        n_meas = len(rows_sc)
        cache: dict = {}

        def fun_cached(x: np.ndarray) -> np.ndarray:
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = fun(x)
            return cache[key]

        def jac(x: np.ndarray) -> np.ndarray:
            f0 = fun_cached(x)
            J = np.zeros((len(f0), len(x)))
            for j in range(n_par):
                xp = x.copy()
                h = 1e-7 * max(1.0, abs(x[j]))
                xp[j] += h
                J[:, j] = (fun(xp) - f0) / h
            Jp, _ = _pose_jacobian(x[:n_par], obs, W, pl, trajectory, estimate_clock_offset,
                                   clock0, sig_pl)
            for k in range(len(sd)):
                rows = np.flatnonzero(rows_sc == k)
                B = np.zeros((6, 6))                      # base-frame -> map-frame correction
                B[:3, :3] = B[3:, 3:] = Rs[k]
                J[rows[:, None], n_par + 6 * k + np.arange(6)] = Jp[rows] @ B
            J[n_meas:, n_par:] = Lw
            return J

        xs = np.r_[scale, np.tile([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4], len(sd))]
        return (sc_o, sc_p, sd, Rs), sig_pl, least_squares(
            fun_cached, x_start, jac=jac, x_scale=xs, loss=loss, method="trf", xtol=1e-12,
            ftol=1e-12, gtol=1e-12)

    sc_info, sol_sig, sol = solve(planes, x0)
    n_rej = {}
    if len(planes):
        # reject bright returns that are not on the plate (residual / extent), solve again
        xc, _, sp_p = unpack(sol.x, *sc_info)
        r_pl = _plane_residuals(xc, planes, trajectory, estimate_clock_offset, clock0, sp_p)
        rms_pl = float(np.sqrt(np.mean(r_pl ** 2)))
        keep = np.abs(r_pl) <= reject_k * max(rms_pl, 1e-6)
        if (planes.half_extent_m > 0).any():
            p = _map_points(xc, planes.stamps_ns, planes.points_lidar, trajectory,
                            estimate_clock_offset, clock0, sp_p) - planes.centers_map
            d_in = p - planes.normals_map * np.einsum("ij,ij->i", p, planes.normals_map)[:, None]
            lim = np.where(planes.half_extent_m > 0, planes.half_extent_m * 1.05, np.inf)
            keep &= np.linalg.norm(d_in, axis=1) <= lim
        if not keep.all() and obs.n_equations + int(keep.sum()) > n_par:
            for tid in np.unique(planes.target_ids[~keep]):
                n_rej[int(tid)] = int(np.count_nonzero(planes.target_ids[~keep] == tid))
            planes = planes.subset(keep)
            n_eq = obs.n_equations + len(planes)
            sc_info, sol_sig, sol = solve(planes, sol.x)
    m_used = obs.n_equations
    n_scene = sc_info[2].size
    fun_meas = sol.fun[:len(sol.fun) - n_scene]
    r = fun_meas[:m * 3].reshape(-1, 3) * point_sigma_m  # in each observation's basis (m)
    dof = n_eq - n_par - n_scene if n_eq - n_par - n_scene > 0 else n_eq - n_par
    s0 = math.sqrt(float(fun_meas @ fun_meas) / dof)
    J = sol.jac
    Jm = J[:len(fun_meas)]
    try:
        N_inv = np.linalg.inv(Jm[:, :n_par].T @ Jm[:, :n_par])
        cov = N_inv * s0 ** 2
    except np.linalg.LinAlgError:
        N_inv = None
        cov = np.full((n_par, n_par), np.inf)
    cov_meas = cov.copy()
    if scene_poses and N_inv is not None:
        # joint adjustment: the measurement rows scaled by the a-posteriori factor, the
        # priors as given; the calibration block of the inverse is its total covariance
        Jp = J[len(fun_meas):]
        try:
            cov = np.linalg.inv(Jm.T @ Jm / s0 ** 2 + Jp.T @ Jp)[:n_par, :n_par]
        except np.linalg.LinAlgError:
            cov = np.full((n_par, n_par), np.inf)
    elif pose_sigma is not None and N_inv is not None:
        Jpose, row_st = _pose_jacobian(sol.x, obs, W, planes, trajectory,
                                       estimate_clock_offset, clock0, sol_sig)
        scene = _scene_of(row_st)
        A = N_inv @ Jm[:, :n_par].T                                   # dx = -A dr
        for sc in np.unique(scene):
            sel = scene == sc
            sd = _scene_sigma(pose_sigma, row_st[sel])
            S = A[:, sel] @ Jpose[sel]                                # (n_par, 6)
            cov = cov + (S * sd ** 2) @ S.T
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sig, sig)
    x, _, sp_p = unpack(sol.x, *sc_info)
    cal = CalibrationConfig(
        lever_arm_m=[float(v) for v in x[0:3]], boresight_rpy_deg=[float(v) for v in x[3:6]],
        gnss_lever_arm_m=list(initial.gnss_lever_arm_m),
        lidar_clock_offset_s=float(x[6]) if estimate_clock_offset
        else initial.lidar_clock_offset_s,
        odom_scale=initial.odom_scale)
    sigma = {"lever_arm_m": sig[0:3], "boresight_rpy_deg": sig[3:6]}
    if pose_sigma is not None:
        sig_m = np.sqrt(np.maximum(np.diag(cov_meas), 0.0))
        sigma["targets_only_lever_arm_m"] = sig_m[0:3]
        sigma["targets_only_boresight_rpy_deg"] = sig_m[3:6]
    if estimate_clock_offset:
        sigma["lidar_clock_offset_s"] = float(sig[6])
    plane_res = {}
    if len(planes):
        r_pl = _plane_residuals(x, planes, trajectory, estimate_clock_offset, clock0, sp_p)
        for tid in np.unique(planes.target_ids):
            sel = planes.target_ids == tid
            plane_res[int(tid)] = (int(sel.sum()), n_rej.get(int(tid), 0),
                                   float(np.sqrt(np.mean(r_pl[sel] ** 2))))
        for tid, k in n_rej.items():
            plane_res.setdefault(tid, (0, k, float("nan")))
        rms_all = np.r_[r.ravel(), r_pl]
        rms = float(np.sqrt(np.sum(rms_all ** 2) / n_eq))
    else:
        rms = float(np.sqrt(np.sum(r ** 2) / max(m_used, 1))) if m else float("nan")
    log.info("calibration: %d observations, %d plane points, rms %.4f m, s0 %.4f",
             m, len(planes), rms, s0)
    res = CalibrationResult(cal, sigma, -r, rms, s0, m, n_par, corr, bool(sol.success),
                            str(sol.message), obs.target_ids.copy(), plane_res, len(planes))
    if scene_poses:
        c = sol.x[n_par:].reshape(-1, 6)
        res.scene_corrections = np.c_[c[:, :3], np.degrees(c[:, 3:])]
    return res


def combine_sessions(values: np.ndarray, covariances: np.ndarray) -> dict:
    """Combine independent calibration sessions (repeated calibration drives).

    ``values`` (N, 6): lever arm x, y, z (m), boresight roll, pitch, yaw (deg) of each
    session; ``covariances`` (N, 6, 6) their total covariance (targets + trajectory). The
    trajectory's attitude error at the scenes is shared by all scenes of one drive (the
    filter's bias estimates carry it from stop to stop) but independent between drives, so
    only repeating the drive averages it. Returns the inverse-covariance weighted mean
    ``x = (sum C_i^-1)^-1 sum C_i^-1 x_i`` with ``C = (sum C_i^-1)^-1`` and the consistency
    test ``chi2 = sum (x_i - x)^T C_i^-1 (x_i - x)`` on ``6 (N - 1)`` degrees of freedom:
    when the sessions scatter more than their covariances say (``chi2 / dof > 1``), ``C`` is
    scaled by that factor (``sigma`` is then the honest one, ``sigma_formal`` the unscaled).
    """
    x = np.asarray(values, float).reshape(-1, 6)
    C = np.asarray(covariances, float).reshape(-1, 6, 6)
    n = len(x)
    if n < 2 or len(C) != n:
        raise ValueError("combine: need at least two sessions, each with a 6x6 covariance")
    if not (np.isfinite(x).all() and np.isfinite(C).all()):
        raise ValueError("combine: non-finite calibration or covariance")
    try:
        Ci = np.linalg.inv(C)
        N = Ci.sum(axis=0)
        C_mean = np.linalg.inv(N)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"combine: singular covariance ({exc})") from exc
    mean = C_mean @ np.einsum("nij,nj->i", Ci, x)
    d = x - mean
    chi2 = float(np.einsum("ni,nij,nj->", d, Ci, d))
    dof = 6 * (n - 1)
    factor = max(chi2 / dof, 1.0)
    sig_formal = np.sqrt(np.diag(C_mean))
    return {"value": mean, "covariance": C_mean * factor, "sigma": sig_formal * math.sqrt(factor),
            "sigma_formal": sig_formal, "chi2": chi2, "dof": dof, "variance_factor": factor,
            "sessions": n, "residuals": d}
