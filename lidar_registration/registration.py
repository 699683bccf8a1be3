"""Scan registration: fine ICP (open3d), coarse global registration, degeneracy analysis.

- :func:`icp` refines a scan against a :class:`RegistrationTarget` (a local map with
  normals, built once and reused for several scans) with open3d point-to-plane ICP
  (or GICP) under a robust kernel (Tukey by default), from an initial pose: the
  georeferenced pose, or a constant-velocity prediction.
- :func:`coarse_register` is the no-prior path of METHODS.md section 3: ground removal
  by z-variance on a grid (optional), FPFH features on the remaining structure,
  RANSAC on feature matches (open3d), then fine ICP.
- :func:`point_to_plane_hessian` and :func:`degeneracy` give the information matrix
  ``H = sum_i J_i^T J_i`` (``J_i = [(p_i x n_i)^T, n_i^T]``, ordering
  ``[rx, ry, rz, tx, ty, tz]`` as open3d) and its eigen-analysis: a long corridor or
  a tunnel leaves the translation along the axis unconstrained (a near-zero
  eigenvalue), which is reported and used by the mapper to keep the prior there.

Coordinates: callers pass points in a frame centred near the sensor (the mapper
subtracts the vehicle position), so the rotational part of ``H`` is about the sensor.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from lidar_registration.arrays import finite_rows

__all__ = [
    "RegistrationConfig",
    "RegistrationTarget",
    "IcpResult",
    "Degeneracy",
    "CoarseResult",
    "downsample",
    "icp",
    "point_to_plane_hessian",
    "degeneracy",
    "remove_ground_zvar",
    "coarse_register",
]

_log = logging.getLogger(__name__)
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

_KERNELS = ("tukey", "huber", "cauchy", "gm", "l2")


@dataclass(frozen=True)
class RegistrationConfig:
    """Fine and coarse registration parameters."""

    method: str = "point_to_plane"  # or "gicp"
    source_voxel_m: float = 0.6  # scan downsampling before ICP
    max_correspondence_m: float = 1.0
    max_iterations: int = 20
    relative_rmse: float = 1e-5
    max_source_points: int = 2000
    kernel: str = "tukey"
    kernel_scale_m: float = 0.3
    normals_knn: int = 12
    degeneracy_threshold: float = 0.03  # min eigenvalue of H_tt / n (normal spread)
    degeneracy_min_lever_m: float = 0.3  # min RMS lever arm of a rotation
    #: q_a / q_r (METHODS.md section 4) from the conjugate local planes of the ICP
    #: correspondences (costs one normal estimation on the source)
    quality_indexes: bool = True
    min_inliers: int = 50
    # coarse (FPFH + RANSAC)
    coarse_voxel_m: float = 0.8
    fpfh_radius_m: float = 4.0
    ransac_distance_m: float = 1.2
    ransac_iterations: int = 200000
    ransac_confidence: float = 0.999
    ground_cell_m: float = 1.0
    ground_zvar_m2: float = 0.01

    def __post_init__(self) -> None:
        if self.method not in ("point_to_plane", "gicp"):
            raise ValueError(f"method must be point_to_plane or gicp, got {self.method!r}")
        if self.kernel not in _KERNELS:
            raise ValueError(f"kernel must be one of {_KERNELS}, got {self.kernel!r}")
        for name in ("source_voxel_m", "max_correspondence_m", "kernel_scale_m",
                     "coarse_voxel_m", "fpfh_radius_m", "ransac_distance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.max_iterations < 1 or self.normals_knn < 3:
            raise ValueError("max_iterations must be >= 1 and normals_knn >= 3")


@dataclass
class Degeneracy:
    """Eigen-analysis of the point-to-plane information matrix."""

    eigenvalues: np.ndarray  # of H / n (ascending)
    min_eig_translation: float  # smallest eigenvalue of H_tt / n (0..1)
    min_lever_rotation_m: float  # smallest RMS lever arm sqrt(eig(H_rr / n))
    degenerate: bool
    directions: list[list[float]] = field(default_factory=list)  # unconstrained [rx..tz]
    condition: float = float("inf")
    constrained_hessian: np.ndarray | None = None  # H with the degenerate part removed


@dataclass
class IcpResult:
    """Result of a fine registration: ``T`` maps source coordinates into the target."""

    T: np.ndarray
    fitness: float
    inlier_rmse_m: float
    n_inliers: int
    hessian: np.ndarray
    degeneracy: Degeneracy
    converged: bool
    q_a_m: float = float("nan")  # absolute consistency of the conjugate local planes
    q_r_rad: float = float("nan")  # relative similarity (RMS normal angle)
    quality_regime: str = ""


@dataclass
class CoarseResult:
    """Coarse (global) registration result followed by ICP refinement."""

    T: np.ndarray
    fitness: float
    inlier_rmse_m: float
    n_correspondences: int
    refined: IcpResult | None


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points,
                                                                                   float)))


def downsample(points: np.ndarray, voxel_m: float, finite: bool = False) -> np.ndarray:
    """Voxel-grid downsample (centroid per voxel, open3d); NaN rows are dropped
    (``finite``: the caller guarantees there are none)."""
    points = np.asarray(points, float).reshape(-1, 3)
    if not finite:
        points = points[finite_rows(points)]
    if len(points) == 0:
        return points
    return np.asarray(_cloud(points).voxel_down_sample(voxel_m).points)


class RegistrationTarget:
    """A registration target (local map) with normals, reusable for several scans."""

    def __init__(self, points: np.ndarray, config: RegistrationConfig | None = None) -> None:
        self.config = config or RegistrationConfig()
        points = np.asarray(points, float).reshape(-1, 3)
        points = points[finite_rows(points)]
        self.points = points
        self.cloud = _cloud(points)
        if len(points) >= self.config.normals_knn:
            self.cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(
                self.config.normals_knn))
            if self.config.method == "gicp":
                self.cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(
                    self.config.normals_knn))
        self.normals = np.asarray(self.cloud.normals)

    def __len__(self) -> int:
        return len(self.points)


def _kernel(cfg: RegistrationConfig):
    reg = o3d.pipelines.registration
    k = cfg.kernel_scale_m
    return {"tukey": lambda: reg.TukeyLoss(k=k), "huber": lambda: reg.HuberLoss(k=k),
            "cauchy": lambda: reg.CauchyLoss(k=k), "gm": lambda: reg.GMLoss(k=k),
            "l2": lambda: reg.L2Loss()}[cfg.kernel]()


def point_to_plane_hessian(points: np.ndarray, normals: np.ndarray,
                           weights: np.ndarray | None = None) -> np.ndarray:
    """``H = sum_i w_i J_i^T J_i`` with ``J_i = [(p_i x n_i)^T, n_i^T]`` (6x6)."""
    J = np.hstack([np.cross(points, normals), normals])
    if weights is not None:
        return (J * weights[:, None]).T @ J
    return J.T @ J


def degeneracy(H: np.ndarray, n: int, threshold: float = 0.03,
               min_lever_m: float = 0.3) -> Degeneracy:
    """Eigen-analysis of a point-to-plane information matrix from ``n`` inliers.

    Translation: the eigenvalues of ``H_tt / n`` lie in [0, 1] (the spread of the surface
    normals along each direction); one below ``threshold`` is an unconstrained
    translation (a corridor's axis). Rotation: ``sqrt(eig(H_rr / n))`` is the RMS lever
    arm (m) that turns a rotation into a residual; below ``min_lever_m`` the rotation
    is unconstrained. Reported ``directions`` are 6-vectors ``[rx, ry, rz, tx, ty, tz]``;
    ``constrained_hessian`` is ``H`` with them projected out, so a fusion with a prior
    keeps the prior along them (solution remapping).
    """
    if n <= 0:
        return Degeneracy(np.zeros(6), 0.0, 0.0, True, [], float("inf"), np.zeros((6, 6)))
    et, Vt = np.linalg.eigh(H[3:, 3:] / n)
    er, Vr = np.linalg.eigh(H[:3, :3] / n)
    dirs = []
    for i in range(3):
        if et[i] < threshold:
            dirs.append(np.r_[np.zeros(3), Vt[:, i]])
        if np.sqrt(max(er[i], 0.0)) < min_lever_m:
            dirs.append(np.r_[Vr[:, i], np.zeros(3)])
    P = np.eye(6)
    for d in dirs:
        P -= np.outer(d, d)
    Hc = P @ H @ P
    w = np.linalg.eigvalsh(H / n)
    cond = float(w[-1] / w[0]) if w[0] > 0 else float("inf")
    return Degeneracy(w, float(et[0]), float(np.sqrt(max(er[0], 0.0))), bool(dirs),
                      [d.tolist() for d in dirs], cond, Hc)


def icp(source_points: np.ndarray, target: RegistrationTarget, T_init: np.ndarray,
        config: RegistrationConfig | None = None, downsampled: bool = False,
        hessian_origin: np.ndarray | None = None, quality: bool | None = None) -> IcpResult:
    """Refine ``T`` (source -> target) from ``T_init`` by robust ICP against ``target``.

    The returned information matrix ``hessian`` is taken about ``hessian_origin`` (target
    coordinates; default: where ``T`` puts the source origin, i.e. the sensor), the
    rotational block thus being rotations about the sensor. ``quality`` overrides
    ``config.quality_indexes`` for this call (q_a / q_r cost a normal estimation on the
    source; the mapper computes them on every few scans only).
    """
    cfg = config or target.config
    src = np.asarray(source_points, float)
    if not downsampled:
        src = downsample(src, cfg.source_voxel_m)
    T_init = np.asarray(T_init, float)

    def empty() -> IcpResult:  # (built only when returned)
        return IcpResult(T_init.copy(), 0.0, float("inf"), 0, np.zeros((6, 6)),
                         degeneracy(np.zeros((6, 6)), 0), False)

    if len(src) < cfg.min_inliers or len(target) < cfg.normals_knn:
        return empty()
    if len(src) > cfg.max_source_points:  # deterministic uniform subsample
        src = src[np.linspace(0, len(src) - 1, cfg.max_source_points).astype(np.int64)]
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=cfg.relative_rmse,
                                      relative_rmse=cfg.relative_rmse,
                                      max_iteration=cfg.max_iterations)
    s = _cloud(src)
    if cfg.method == "gicp":
        s.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(cfg.normals_knn))
        res = reg.registration_generalized_icp(
            s, target.cloud, cfg.max_correspondence_m, T_init,
            reg.TransformationEstimationForGeneralizedICP(epsilon=1e-3, kernel=_kernel(cfg)),
            crit)
    else:
        res = reg.registration_icp(s, target.cloud, cfg.max_correspondence_m, T_init,
                                   reg.TransformationEstimationPointToPlane(_kernel(cfg)),
                                   crit)
    T = np.asarray(res.transformation).copy()
    corr = np.asarray(res.correspondence_set)
    fitness, p2p_rmse = float(res.fitness), float(res.inlier_rmse)
    if len(corr) < cfg.min_inliers:
        out = empty()
        out.fitness = fitness
        out.n_inliers = len(corr)
        return out
    p = src[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
    q = target.points[corr[:, 1]]
    nrm = target.normals[corr[:, 1]]
    r = np.einsum("ij,ij->i", p - q, nrm)
    k = cfg.kernel_scale_m
    w = np.clip(1 - (r / k) ** 2, 0, None) ** 2 if cfg.kernel == "tukey" else None
    o = T[:3, 3] if hessian_origin is None else np.asarray(hessian_origin, float)
    H = point_to_plane_hessian(p - o, nrm, w)
    n_eff = float(w.sum()) if w is not None else float(len(corr))
    deg = degeneracy(H, max(int(round(n_eff)), 1), cfg.degeneracy_threshold,
                     cfg.degeneracy_min_lever_m)
    # the point-to-plane residual RMS of the kernel inliers (open3d's inlier_rmse is
    # the point-to-point distance, dominated by the sampling of the target)
    inl = np.abs(r) < k
    rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else p2p_rmse
    out = IcpResult(T, fitness, rmse, int(len(corr)), H, deg, True)
    if cfg.quality_indexes if quality is None else quality:
        from lidar_registration.quality import scan_to_map_quality

        # conjugate local planes: scan points whose neighbourhood is planar (smallest
        # eigenvalue << middle, not a line), normal = the smallest eigenvector
        s.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(cfg.normals_knn))
        w, v = np.linalg.eigh(np.asarray(s.covariances)[corr[:, 0]])
        planar = (w[:, 0] < 0.05 * w[:, 1]) & (w[:, 1] > 0.05 * w[:, 2])
        ns = v[planar, :, 0] @ T[:3, :3].T
        quality = scan_to_map_quality(p[planar], ns, q[planar], nrm[planar], inlier_m=k)
        out.q_a_m, out.q_r_rad, out.quality_regime = quality.q_a, quality.q_r, quality.regime
    return out


def remove_ground_zvar(points: np.ndarray, cell_m: float = 1.0,
                       zvar_m2: float = 0.01) -> np.ndarray:
    """Drop points of grid cells whose z-variance is below ``zvar_m2`` (flat ground).

    METHODS.md section 3's ground removal; returns the remaining (structure) points.
    """
    points = np.asarray(points, float)
    if len(points) == 0:
        return points
    ij = np.floor(points[:, :2] / cell_m).astype(np.int64)
    _, inv, cnt = np.unique(ij, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    s1 = np.bincount(inv, points[:, 2])
    s2 = np.bincount(inv, points[:, 2] ** 2)
    var = s2 / cnt - (s1 / cnt) ** 2
    return points[var[inv] >= zvar_m2]


def _fpfh(points: np.ndarray, cfg: RegistrationConfig):
    pc = _cloud(points)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * cfg.coarse_voxel_m,
                                                             max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_m, max_nn=100))
    return pc, feat


def coarse_register(source_points: np.ndarray, target_points: np.ndarray,
                    config: RegistrationConfig | None = None, remove_ground: bool = True,
                    seed: int = 0, use_planes: bool = True,
                    plane_accept_fitness: float = 0.6) -> CoarseResult:
    """Global registration without a pose prior, then ICP.

    First the conjugate-plane closed form (:func:`features.plane_initialiser`: planes of
    both clouds from the online EM map, hypotheses from conjugate plane triples, the
    weighted closed form on all matched planes); its ICP result is kept when ICP converges
    with fitness >= ``plane_accept_fitness``. Otherwise (or with ``use_planes=False``, or
    too few planes) FPFH + RANSAC (open3d) and ICP, keeping the better ICP fitness.

    Returns ``T`` mapping source into target coordinates. With ``remove_ground`` the
    FPFH features are computed on the structure left after z-variance ground removal
    (METHODS.md section 3), which makes them more distinctive; the refinement ICP
    uses all points.
    """
    cfg = config or RegistrationConfig()
    reg = o3d.pipelines.registration
    src_all = downsample(source_points, cfg.coarse_voxel_m)
    tgt_all = downsample(target_points, cfg.coarse_voxel_m)
    planar = None
    if use_planes and len(src_all) >= 50 and len(tgt_all) >= 50:
        from lidar_registration.features import plane_initialiser

        T_pl, score, n_planes = plane_initialiser(source_points, target_points)
        if score > 0:
            ref = icp(src_all, RegistrationTarget(tgt_all, cfg), T_pl, cfg, downsampled=True)
            planar = CoarseResult(ref.T if ref.converged else T_pl, score,
                                  ref.inlier_rmse_m, n_planes, ref)
            if ref.converged and ref.fitness >= plane_accept_fitness:
                _log.info("coarse: plane closed form (%d planes, inliers %.2f), ICP fitness "
                          "%.2f", n_planes, score, ref.fitness)
                return planar
    src, tgt = src_all, tgt_all
    if remove_ground:
        s2 = remove_ground_zvar(src_all, cfg.ground_cell_m, cfg.ground_zvar_m2)
        t2 = remove_ground_zvar(tgt_all, cfg.ground_cell_m, cfg.ground_zvar_m2)
        if len(s2) >= 100 and len(t2) >= 100:
            src, tgt = s2, t2
    if len(src) < 10 or len(tgt) < 10:
        return planar or CoarseResult(np.eye(4), 0.0, float("inf"), 0, None)
    o3d.utility.random.seed(seed)
    ps, fs = _fpfh(src, cfg)
    pt, ft = _fpfh(tgt, cfg)
    d = cfg.ransac_distance_m
    res = reg.registration_ransac_based_on_feature_matching(
        ps, pt, fs, ft, True, d, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(cfg.ransac_iterations, cfg.ransac_confidence))
    T0 = np.asarray(res.transformation).copy()
    target = RegistrationTarget(tgt_all, cfg)
    refined = icp(src_all, target, T0, cfg, downsampled=True)
    T = refined.T if refined.converged else T0
    out = CoarseResult(T, float(res.fitness), float(res.inlier_rmse),
                       int(len(res.correspondence_set)), refined)
    if planar is not None and planar.refined.converged and \
            planar.refined.fitness > (refined.fitness if refined.converged else 0.0):
        return planar
    return out
