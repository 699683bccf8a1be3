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

__all__ = ["CalibrationResult", "ControlObservations", "calibrate"]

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
            "a_posteriori_sigma0_m": float(self.s0),
            "observations": int(self.n_observations),
            "parameters": int(self.n_parameters),
            "converged": bool(self.success),
            "target_ids": [int(i) for i in self.target_ids],
            "residuals_m": [[round(float(x), 5) for x in r] for r in res],
        }
        return d


def _model(params: np.ndarray, obs: ControlObservations, traj: PoseTrajectory,
           with_clock: bool, clock0: float) -> np.ndarray:
    lever = params[0:3]
    R_bore = Rotation.from_euler("xyz", params[3:6], degrees=True)
    dt = params[6] if with_clock else clock0
    t = obs.stamps_ns + np.int64(round(dt * 1e9))
    rot, trans, _ = traj.interpolate(t)
    return trans + rot.apply(R_bore.apply(obs.points_lidar) + lever)


def calibrate(obs: ControlObservations, trajectory: PoseTrajectory,
              initial: CalibrationConfig | None = None, estimate_clock_offset: bool = False,
              loss: str = "linear") -> CalibrationResult:
    """Least-squares adjustment of lever arm and boresight (and clock offset).

    ``trajectory``: ``T_map_base(t)`` on the true (GNSS) clock; ``initial``: the start
    (nominal) calibration, whose GNSS lever arm and odometer scale are passed through.
    Raises ``ValueError`` when there are fewer observation equations than parameters or
    observations fall outside the trajectory.
    """
    initial = initial or CalibrationConfig()
    n_par = 7 if estimate_clock_offset else 6
    m = len(obs.stamps_ns)
    W = obs.residual_basis()
    n_eq = obs.n_equations
    if n_eq <= n_par:
        raise ValueError(f"{m} control observations give {n_eq} equations for {n_par} "
                         "parameters: need more")
    t_chk = obs.stamps_ns + int(round(initial.lidar_clock_offset_s * 1e9))
    if not trajectory.covers(t_chk).all():
        raise ValueError("control observations outside the trajectory span")
    x0 = np.r_[np.asarray(initial.lever_arm_m, float),
               np.asarray(initial.boresight_rpy_deg, float)]
    if estimate_clock_offset:
        x0 = np.r_[x0, initial.lidar_clock_offset_s]

    def fun(x: np.ndarray) -> np.ndarray:
        r = _model(x, obs, trajectory, estimate_clock_offset,
                   initial.lidar_clock_offset_s) - obs.points_map
        return np.einsum("mij,mj->mi", W, r).ravel()

    scale = np.r_[np.full(3, 0.01), np.full(3, 0.01)]
    if estimate_clock_offset:
        scale = np.r_[scale, 1e-3]
    sol = least_squares(fun, x0, x_scale=scale, loss=loss, method="trf", xtol=1e-12,
                        ftol=1e-12, gtol=1e-12, diff_step=1e-7)
    r = sol.fun.reshape(-1, 3)          # in each observation's residual basis
    dof = n_eq - n_par
    s0 = math.sqrt(float(sol.fun @ sol.fun) / dof)
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J) * s0 ** 2
    except np.linalg.LinAlgError:
        cov = np.full((n_par, n_par), np.inf)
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
    if estimate_clock_offset:
        sigma["lidar_clock_offset_s"] = float(sig[6])
    rms = float(np.sqrt(np.sum(r ** 2) / n_eq)) if m else float("nan")
    log.info("calibration: %d observations, rms %.4f m, s0 %.4f m", m, rms, s0)
    return CalibrationResult(cal, sigma, -r, rms, s0, m, n_par, corr, bool(sol.success),
                             str(sol.message), obs.target_ids.copy())
