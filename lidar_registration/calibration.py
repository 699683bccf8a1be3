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

__all__ = ["CalibrationResult", "ControlObservations", "PlaneObservations", "calibrate"]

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
            "target_ids": [int(i) for i in self.target_ids],
            "residuals_m": [[round(float(x), 5) for x in r] for r in res],
        }
        if self.plane_residuals:
            d["adjustment"]["plane_targets"] = {
                "columns": "target id: [points used, points rejected, rms point-to-plane (m)]",
                **{int(k): [int(v[0]), int(v[1]), round(float(v[2]), 5)]
                   for k, v in sorted(self.plane_residuals.items())}}
        return d


def _map_points(params: np.ndarray, stamps_ns: np.ndarray, points_lidar: np.ndarray,
                traj: PoseTrajectory, with_clock: bool, clock0: float) -> np.ndarray:
    lever = params[0:3]
    R_bore = Rotation.from_euler("xyz", params[3:6], degrees=True)
    dt = params[6] if with_clock else clock0
    t = stamps_ns + np.int64(round(dt * 1e9))
    # one pose per distinct stamp (plane points share their scan's stamp)
    t_u, inv = np.unique(t, return_inverse=True)
    rot, trans, _ = traj.interpolate(t_u)
    q = R_bore.apply(points_lidar) + lever
    return trans[inv] + rot[inv].apply(q) if len(t_u) < len(t) else trans + rot.apply(q)


def _plane_sigma(x, planes, traj, with_clock, clock0) -> np.ndarray:
    """Per-equation sigma: the range noise seen along the plate normal."""
    ray = _map_points(x, planes.stamps_ns, planes.points_lidar, traj, with_clock, clock0) - \
        _map_points(x, planes.stamps_ns, np.zeros_like(planes.points_lidar), traj, with_clock,
                    clock0)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
    cos_i = np.abs(np.einsum("ij,ij->i", ray, planes.normals_map))
    return planes.sigma_m * np.maximum(cos_i, 0.3)


def _plane_residuals(x, planes, traj, with_clock, clock0) -> np.ndarray:
    p = _map_points(x, planes.stamps_ns, planes.points_lidar, traj, with_clock, clock0)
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


def calibrate(obs: ControlObservations | None, trajectory: PoseTrajectory,
              initial: CalibrationConfig | None = None, estimate_clock_offset: bool = False,
              loss: str = "linear", planes: PlaneObservations | None = None,
              point_sigma_m: float = 1.0, reject_k: float = 4.0,
              pose_sigma=None) -> CalibrationResult:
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

    def solve(pl: PlaneObservations, x_start: np.ndarray):
        sig_pl = _plane_sigma(x_start, pl, trajectory, estimate_clock_offset, clock0)

        def fun(x: np.ndarray) -> np.ndarray:
            parts = []
            if m:
                r = _map_points(x, obs.stamps_ns, obs.points_lidar, trajectory,
                                estimate_clock_offset, clock0) - obs.points_map
                parts.append(np.einsum("mij,mj->mi", W, r).ravel())
            if len(pl):
                parts.append(_plane_residuals(x, pl, trajectory, estimate_clock_offset,
                                              clock0) / sig_pl)
            return np.concatenate(parts)

        return sig_pl, least_squares(fun, x_start, x_scale=scale, loss=loss, method="trf",
                                     xtol=1e-12, ftol=1e-12, gtol=1e-12, diff_step=1e-7)

    sol_sig, sol = solve(planes, x0)
    n_rej = {}
    if len(planes):
        # reject bright returns that are not on the plate (residual / extent), solve again
        r_pl = _plane_residuals(sol.x, planes, trajectory, estimate_clock_offset, clock0)
        rms_pl = float(np.sqrt(np.mean(r_pl ** 2)))
        keep = np.abs(r_pl) <= reject_k * max(rms_pl, 1e-6)
        if (planes.half_extent_m > 0).any():
            p = _map_points(sol.x, planes.stamps_ns, planes.points_lidar, trajectory,
                            estimate_clock_offset, clock0) - planes.centers_map
            d_in = p - planes.normals_map * np.einsum("ij,ij->i", p, planes.normals_map)[:, None]
            lim = np.where(planes.half_extent_m > 0, planes.half_extent_m * 1.05, np.inf)
            keep &= np.linalg.norm(d_in, axis=1) <= lim
        if not keep.all() and obs.n_equations + int(keep.sum()) > n_par:
            for tid in np.unique(planes.target_ids[~keep]):
                n_rej[int(tid)] = int(np.count_nonzero(planes.target_ids[~keep] == tid))
            planes = planes.subset(keep)
            n_eq = obs.n_equations + len(planes)
            sol_sig, sol = solve(planes, sol.x)
    m_used = obs.n_equations
    r = sol.fun[:m * 3].reshape(-1, 3) * point_sigma_m  # in each observation's basis (m)
    dof = n_eq - n_par
    s0 = math.sqrt(float(sol.fun @ sol.fun) / dof)
    J = sol.jac
    try:
        N_inv = np.linalg.inv(J.T @ J)
        cov = N_inv * s0 ** 2
    except np.linalg.LinAlgError:
        N_inv = None
        cov = np.full((n_par, n_par), np.inf)
    cov_meas = cov.copy()
    if pose_sigma is not None and N_inv is not None:
        Jp, row_st = _pose_jacobian(sol.x, obs, W, planes, trajectory, estimate_clock_offset,
                                    clock0, sol_sig)
        scene = _scene_of(row_st)
        A = N_inv @ J.T                                              # dx = -A dr
        for sc in np.unique(scene):
            sel = scene == sc
            sd = np.asarray(pose_sigma(int(np.mean(row_st[sel]))) if callable(pose_sigma)
                            else pose_sigma, float).reshape(6)
            sd = np.r_[sd[:3], np.radians(sd[3:])]
            S = A[:, sel] @ Jp[sel]                                  # (n_par, 6)
            cov = cov + (S * sd ** 2) @ S.T
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sig, sig)
    x = sol.x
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
        r_pl = _plane_residuals(x, planes, trajectory, estimate_clock_offset, clock0)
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
    return CalibrationResult(cal, sigma, -r, rms, s0, m, n_par, corr, bool(sol.success),
                             str(sol.message), obs.target_ids.copy(), plane_res, len(planes))
