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
    ``target_ids`` (M,) (for reporting)."""

    stamps_ns: np.ndarray
    points_lidar: np.ndarray
    points_map: np.ndarray
    target_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, np.int64).reshape(-1)
        self.points_lidar = np.asarray(self.points_lidar, float).reshape(-1, 3)
        self.points_map = np.asarray(self.points_map, float).reshape(-1, 3)
        m = len(self.stamps_ns)
        if len(self.points_lidar) != m or len(self.points_map) != m:
            raise ValueError("control observations: stamps / points_lidar / points_map sizes")
        if len(self.target_ids) != m:
            self.target_ids = np.arange(m)

    @classmethod
    def from_json(cls, doc: dict) -> ControlObservations:
        """From the simulator's ``control_points.json`` (or the same structure).

        ``targets: [{id, center_enu}]``, ``observations: [{stamp_ns, target_id, p_lidar |
        centroid_lidar_true, [p_map | centroid_enu_true]}]``: an observation's map position
        is its own ``p_map`` / ``centroid_enu_true`` when given (the surveyed position of
        the observed point), else the target centre.
        """
        centers = {int(t["id"]): t["center_enu"] for t in doc.get("targets", [])}
        st, pl, pm, ids = [], [], [], []
        for ob in doc.get("observations", []):
            p_l = ob.get("p_lidar", ob.get("centroid_lidar_true"))
            p_m = ob.get("p_map", ob.get("centroid_enu_true",
                                         centers.get(int(ob.get("target_id", -1)))))
            if p_l is None or p_m is None:
                continue
            st.append(int(ob["stamp_ns"]))
            pl.append(p_l)
            pm.append(p_m)
            ids.append(int(ob.get("target_id", -1)))
        return cls(np.asarray(st, np.int64), np.asarray(pl, float).reshape(-1, 3),
                   np.asarray(pm, float).reshape(-1, 3), np.asarray(ids, int))


@dataclass
class CalibrationResult:
    """Adjusted calibration, formal sigmas, residuals and the adjustment statistics."""

    calibration: CalibrationConfig
    sigma: dict
    residuals_m: np.ndarray           # (M, 3) p_map_observed - p_map_adjusted
    rms_m: float
    s0: float
    n_observations: int
    n_parameters: int
    correlation: np.ndarray
    success: bool
    message: str

    def as_yaml_dict(self) -> dict:
        """The calibration YAML (DEVELOPING.md keys) plus an ``adjustment`` section."""
        d = self.calibration.as_dict()
        res = self.residuals_m
        d["adjustment"] = {
            "sigma": {k: [float(x) for x in v] if isinstance(v, (list, np.ndarray))
                      else float(v) for k, v in self.sigma.items()},
            "residual_rms_m": float(self.rms_m),
            "residual_rms_enu_m": [float(np.sqrt(np.mean(res[:, i] ** 2))) if len(res)
                                   else float("nan") for i in range(3)],
            "residual_max_m": float(np.linalg.norm(res, axis=1).max()) if len(res) else 0.0,
            "a_posteriori_sigma0_m": float(self.s0),
            "observations": int(self.n_observations),
            "parameters": int(self.n_parameters),
            "converged": bool(self.success),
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
    if 3 * m <= n_par:
        raise ValueError(f"{m} control observations give {3 * m} equations for {n_par} "
                         "parameters: need more")
    t_chk = obs.stamps_ns + int(round(initial.lidar_clock_offset_s * 1e9))
    if not trajectory.covers(t_chk).all():
        raise ValueError("control observations outside the trajectory span")
    x0 = np.r_[np.asarray(initial.lever_arm_m, float),
               np.asarray(initial.boresight_rpy_deg, float)]
    if estimate_clock_offset:
        x0 = np.r_[x0, initial.lidar_clock_offset_s]

    def fun(x: np.ndarray) -> np.ndarray:
        return (_model(x, obs, trajectory, estimate_clock_offset,
                       initial.lidar_clock_offset_s) - obs.points_map).ravel()

    scale = np.r_[np.full(3, 0.01), np.full(3, 0.01)]
    if estimate_clock_offset:
        scale = np.r_[scale, 1e-3]
    sol = least_squares(fun, x0, x_scale=scale, loss=loss, method="trf", xtol=1e-12,
                        ftol=1e-12, gtol=1e-12, diff_step=1e-7)
    r = sol.fun.reshape(-1, 3)
    dof = 3 * m - n_par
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
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))) if m else float("nan")
    log.info("calibration: %d observations, rms %.4f m, s0 %.4f m", m, rms, s0)
    return CalibrationResult(cal, sigma, -r, rms, s0, m, n_par, corr, bool(sol.success),
                             str(sol.message))
