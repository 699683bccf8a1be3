"""Conjugate features between two datasets and their registration (METHODS.md section 4).

Pipeline of :func:`align_clouds` (no initial guess needed):

1. Coarse alignment from point descriptors: open3d FPFH features + RANSAC on a coarse voxel
   grid (``coarse_align``) -- only to bootstrap the feature correspondences.
2. Planar features of each dataset from the online-EM planar map
   (:class:`lidar_registration.planes.OnlinePlanarMap`, fed tile by tile), each with its
   support points and an uncertainty (normal angle and offset sigmas).
3. Conjugate features: planes matched under the current transform (normal angle, offset and
   rectangle overlap, one-to-one); lines from the intersections of matched non-parallel
   planes; conjugate points from the intersections of matched plane triples (corners);
   point groups (compact non-planar clusters, e.g. poles): their centroids as conjugate
   points and the major eigenvector of a linear group as a conjugate direction.
4. The weighted closed form (:func:`lidar_registration.similarity.estimate_similarity`),
   then re-matching with the new transform and tighter gates (the closed form itself has no
   iteration or initial value; re-matching only updates which features are conjugate).
5. Quality q_a / q_r (:mod:`lidar_registration.quality`).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.spatial import cKDTree

from lidar_registration.planes import (
    OnlinePlanarMap,
    PlanarMapConfig,
    rectangle_corners,
    voxel_downsample,
)
from lidar_registration.quality import QualityThresholds, registration_quality
from lidar_registration.similarity import (
    ConjugateFeatures,
    SimilarityError,
    apply_similarity,
    estimate_similarity,
)

LOG = logging.getLogger(__name__)

__all__ = [
    "AlignConfig",
    "AlignResult",
    "PlaneFeature",
    "align_clouds",
    "coarse_align",
    "conjugate_features",
    "extract_planes",
    "match_planes",
]


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """Parameters of :func:`align_clouds`."""

    coarse_voxel_m: float = 1.0
    coarse_feature_radius_m: float = 5.0
    coarse_distance_m: float = 1.5
    coarse_iterations: int = 200000
    plane_voxel_m: float = 0.2
    tile_m: float = 25.0
    min_plane_support: int = 200
    min_plane_extent_m: float = 2.0
    sigma_m: float = 0.03
    normal_sigma_floor_rad: float = 2e-4
    offset_sigma_floor_m: float = 0.005
    match_angle_deg: tuple[float, ...] = (10.0, 2.0, 0.5)
    match_offset_m: tuple[float, ...] = (1.5, 0.3, 0.1)
    overlap_slack_m: float = 2.0
    use_lines: bool = True
    use_corners: bool = True
    corner_min_singular: float = 0.3
    corner_max_distance_m: float = 3.0
    fix_scale: bool = False
    seed: int = 0


@dataclasses.dataclass
class PlaneFeature:
    """A planar feature: ``normal . x = offset``, rectangle, support points, uncertainty."""

    normal: np.ndarray
    offset: float
    center: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    extent: np.ndarray
    points: np.ndarray
    sigma_normal_rad: float
    sigma_offset_m: float

    @property
    def corners(self) -> np.ndarray:
        return rectangle_corners(self.center, self.axis_u, self.axis_v, self.extent)


@dataclasses.dataclass
class AlignResult:
    """Registration result: ``T_target_source`` (4x4 similarity), scale, quality, counts."""

    T_target_source: np.ndarray
    scale: float
    q_a: float
    q_r: float
    regime: str
    regime_text: str
    n_planes: int
    n_lines: int
    n_points: int
    T_coarse: np.ndarray
    coarse_fitness: float

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        d = dataclasses.asdict(self)
        d["T_target_source"] = self.T_target_source.tolist()
        d["T_coarse"] = self.T_coarse.tolist()
        return d


def _o3d_cloud(points):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return pc


def coarse_align(points_source: np.ndarray, points_target: np.ndarray,
                 config: AlignConfig | None = None) -> tuple[np.ndarray, float]:
    """FPFH + RANSAC alignment with no initial guess: (T_target_source, inlier fitness)."""
    import open3d as o3d

    c = config or AlignConfig()
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(c.seed)
    clouds, feats = [], []
    for pts in (points_source, points_target):
        pc = _o3d_cloud(voxel_downsample(np.asarray(pts, float), c.coarse_voxel_m))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
            radius=2.0 * c.coarse_voxel_m, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(
            radius=c.coarse_feature_radius_m, max_nn=100))
        clouds.append(pc)
        feats.append(f)
    result = reg.registration_ransac_based_on_feature_matching(
        clouds[0], clouds[1], feats[0], feats[1], True, c.coarse_distance_m,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(c.coarse_distance_m)],
        reg.RANSACConvergenceCriteria(c.coarse_iterations, 0.999))
    return np.asarray(result.transformation, dtype=np.float64), float(result.fitness)


def _tiles(points: np.ndarray, tile_m: float) -> list[np.ndarray]:
    """Point indices per xy tile, ordered along the cloud's principal horizontal axis."""
    xy = points[:, :2]
    keys = np.floor((xy - xy.min(axis=0)) / tile_m).astype(np.int64)
    flat = keys[:, 0] * (keys[:, 1].max() + 1) + keys[:, 1]
    uniq, inverse = np.unique(flat, return_inverse=True)
    centres = np.stack([np.bincount(inverse, weights=xy[:, k]) for k in range(2)], axis=1)
    centres /= np.bincount(inverse)[:, None]
    mu = centres.mean(axis=0)
    _, _, vt = np.linalg.svd(centres - mu, full_matrices=False)
    order_tiles = np.argsort((centres - mu) @ vt[0])
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(uniq) + 1))
    groups = [order[bounds[t]:bounds[t + 1]] for t in range(len(uniq))]
    return [groups[t] for t in order_tiles]


def extract_planes(points: np.ndarray, config: AlignConfig | None = None,
                   planes_config: PlanarMapConfig | None = None) -> list[PlaneFeature]:
    """Planar features of a (map) cloud via the online EM planar map, fed tile by tile."""
    c = config or AlignConfig()
    pts = voxel_downsample(np.asarray(points, float), c.plane_voxel_m)
    pm_cfg = planes_config or PlanarMapConfig(sigma_m=c.sigma_m, voxel_m=c.plane_voxel_m,
                                              max_active_points=60000, seed=c.seed)
    pmap = OnlinePlanarMap(pm_cfg)
    for idx in _tiles(pts, c.tile_m):
        tile = pts[idx]
        origin = np.r_[tile[:, :2].mean(axis=0), np.percentile(tile[:, 2], 5) + 2.0]
        pmap.update(tile, origin)
    tree = cKDTree(pts)
    out = []
    for p in pmap.planes:
        if p.support < c.min_plane_support or min(p.extent) < c.min_plane_extent_m:
            continue
        near = tree.query_ball_point(p.center, 0.5 * float(np.hypot(*p.extent)) + 0.5)
        q = pts[near]
        rel = q - p.center
        on = (np.abs(rel @ p.normal) < 2.5 * c.sigma_m) \
            & (np.abs(rel @ p.axis_u) <= 0.5 * p.extent[0]) \
            & (np.abs(rel @ p.axis_v) <= 0.5 * p.extent[1])
        q = q[on]
        if len(q) < c.min_plane_support:
            continue
        n_pts = len(q)
        lam2 = max(min(p.extent) ** 2 / 12.0, 1e-6)
        s_n = float(np.hypot(c.sigma_m / np.sqrt(n_pts * lam2), c.normal_sigma_floor_rad))
        s_d = float(np.hypot(c.sigma_m / np.sqrt(n_pts), c.offset_sigma_floor_m))
        out.append(PlaneFeature(normal=p.normal, offset=p.offset, center=p.center,
                                axis_u=p.axis_u, axis_v=p.axis_v, extent=p.extent, points=q,
                                sigma_normal_rad=s_n, sigma_offset_m=s_d))
    return out


def match_planes(src: list[PlaneFeature], tgt: list[PlaneFeature], T_target_source: np.ndarray,
                 max_angle_deg: float, max_offset_m: float, slack_m: float = 2.0
                 ) -> list[tuple[int, int, float]]:
    """One-to-one plane matches (i_source, j_target, sign) under a transform.

    Gates: angle between the mapped source normal and the target normal (sign-free),
    distance of the mapped source centre to the target plane, overlap of the rectangles
    (target frame, grown by ``slack_m``). ``sign`` makes the target normal agree.
    """
    if not src or not tgt:
        return []
    sR = T_target_source[:3, :3]
    R = sR / np.cbrt(np.linalg.det(sR))
    ns = np.array([p.normal for p in src]) @ R.T
    cs = apply_similarity(T_target_source, np.array([p.center for p in src]))
    corners_s = apply_similarity(T_target_source, np.vstack([p.corners for p in src]))
    corners_s = corners_s.reshape(len(src), 4, 3)
    nt = np.array([p.normal for p in tgt])
    dt = np.array([p.offset for p in tgt])
    ct = np.array([p.center for p in tgt])
    ut = np.array([p.axis_u for p in tgt])
    vt = np.array([p.axis_v for p in tgt])
    ht = np.array([p.extent for p in tgt]) * 0.5
    dot = ns @ nt.T
    ang = np.degrees(np.arccos(np.clip(np.abs(dot), 0, 1)))
    off = np.abs(cs @ nt.T - dt[None, :])
    rel = corners_s[:, None, :, :] - ct[None, :, None, :]
    a = np.einsum("ijmc,jc->ijm", rel, ut)
    b = np.einsum("ijmc,jc->ijm", rel, vt)
    overlap = (a.min(axis=2) <= ht[None, :, 0] + slack_m) \
        & (a.max(axis=2) >= -ht[None, :, 0] - slack_m) \
        & (b.min(axis=2) <= ht[None, :, 1] + slack_m) \
        & (b.max(axis=2) >= -ht[None, :, 1] - slack_m)
    ok = (ang <= max_angle_deg) & (off <= max_offset_m) & overlap
    score = np.where(ok, ang / max_angle_deg + off / max_offset_m, np.inf)
    matches = []
    used_s, used_t = set(), set()
    for flat in np.argsort(score, axis=None):
        i, j = np.unravel_index(flat, score.shape)
        if not np.isfinite(score[i, j]):
            break
        if i in used_s or j in used_t:
            continue
        used_s.add(i)
        used_t.add(j)
        matches.append((int(i), int(j), 1.0 if dot[i, j] >= 0 else -1.0))
    return matches


def _fit_plane(points: np.ndarray, sign_ref: np.ndarray, config: AlignConfig) -> PlaneFeature:
    mu = points.mean(axis=0)
    _, sv, vt = np.linalg.svd(points - mu, full_matrices=False)
    n = vt[2] if vt[2] @ sign_ref >= 0 else -vt[2]
    u = vt[0]
    v = np.cross(n, u)
    rel = points - mu
    a, b = rel @ u, rel @ v
    N = len(points)
    rms = sv[2] / np.sqrt(N)
    lam2 = max((sv[1] ** 2) / N, 1e-6)
    sigma = max(rms, config.sigma_m / 3)
    s_n = float(np.hypot(sigma / np.sqrt(N * lam2), config.normal_sigma_floor_rad))
    s_d = float(np.hypot(sigma / np.sqrt(N), config.offset_sigma_floor_m))
    center = mu + 0.5 * (a.min() + a.max()) * u + 0.5 * (b.min() + b.max()) * v
    return PlaneFeature(normal=n, offset=float(n @ mu), center=center, axis_u=u, axis_v=v,
                        extent=np.array([np.ptp(a), np.ptp(b)]), points=points,
                        sigma_normal_rad=s_n, sigma_offset_m=s_d)


def overlap_planes(src: list[PlaneFeature], tgt: list[PlaneFeature],
                   matches: list[tuple[int, int, float]], T_target_source: np.ndarray,
                   config: AlignConfig | None = None, radius_m: float | None = None):
    """Re-fit each matched pair on the common patch only (points within ``radius_m`` of the
    other dataset's support under the current transform): conjugate planes are then the
    same physical patch, which matters for surfaces that are only nearly flat."""
    c = config or AlignConfig()
    r = radius_m if radius_m is not None else 2.0 * c.plane_voxel_m
    sR = T_target_source[:3, :3]
    R = sR / np.cbrt(np.linalg.det(sR))
    new_s, new_t, new_m = [], [], []
    for i, j, _sgn in matches:
        ps, pt = src[i].points, tgt[j].points
        ps_t = apply_similarity(T_target_source, ps)
        ds, _ = cKDTree(pt).query(ps_t, distance_upper_bound=r)
        dt, _ = cKDTree(ps_t).query(pt, distance_upper_bound=r)
        ms, mt = ds < r, dt < r
        if ms.sum() < c.min_plane_support // 2 or mt.sum() < c.min_plane_support // 2:
            continue
        fs = _fit_plane(ps[ms], src[i].normal, c)
        ft = _fit_plane(pt[mt], R @ fs.normal, c)
        new_m.append((len(new_s), len(new_t), 1.0))
        new_s.append(fs)
        new_t.append(ft)
    return new_s, new_t, new_m


def conjugate_features(src: list[PlaneFeature], tgt: list[PlaneFeature],
                       matches: list[tuple[int, int, float]], config: AlignConfig | None = None
                       ) -> tuple[ConjugateFeatures, list[np.ndarray]]:
    """Conjugate planes, lines (plane intersections) and corner points of matched planes.

    Returns the features and, per conjugate plane, its source support points (for q_a).
    """
    c = config or AlignConfig()
    if not matches:
        return ConjugateFeatures(), []
    ps = np.array([np.r_[src[i].normal, src[i].offset] for i, _, _ in matches])
    pt = np.array([s * np.r_[tgt[j].normal, tgt[j].offset] for _, j, s in matches])
    s_n = np.array([np.hypot(src[i].sigma_normal_rad, tgt[j].sigma_normal_rad)
                    for i, j, _ in matches])
    s_d = np.array([np.hypot(src[i].sigma_offset_m, tgt[j].sigma_offset_m)
                    for i, j, _ in matches])
    kw = dict(planes_source=ps, planes_target=pt, plane_normal_weights=1.0 / s_n ** 2,
              plane_offset_weights=1.0 / s_d ** 2)
    centres_s = np.array([src[i].center for i, _, _ in matches])
    centres_t = np.array([tgt[j].center for _, j, _ in matches])
    K = len(matches)
    if c.use_lines and K >= 2:
        lines_s, lines_t, w_dir, w_pt = [], [], [], []
        for a in range(K):
            for b in range(a + 1, K):
                ls = np.cross(ps[a, :3], ps[b, :3])
                sin = np.linalg.norm(ls)
                if sin < 0.5:
                    continue
                lt = np.cross(pt[a, :3], pt[b, :3])
                pairs = ((ps, centres_s, ls, lines_s), (pt, centres_t, lt, lines_t))
                for P_, C_, l_, out in pairs:
                    l_ = l_ / np.linalg.norm(l_)
                    A = np.vstack([P_[a, :3], P_[b, :3], l_])
                    x = np.linalg.solve(A, [P_[a, 3], P_[b, 3], l_ @ (0.5 * (C_[a] + C_[b]))])
                    out.append(np.r_[x, l_])
                w_dir.append(0.5 * sin ** 2 / (s_n[a] ** 2 + s_n[b] ** 2))
                w_pt.append(0.5 * sin ** 2 / (s_d[a] ** 2 + s_d[b] ** 2))
        if lines_s:
            kw.update(lines_source=np.array(lines_s), lines_target=np.array(lines_t),
                      line_direction_weights=np.array(w_dir), line_point_weights=np.array(w_pt))
    if c.use_corners and K >= 3:
        pts_s, pts_t, w = [], [], []
        from itertools import combinations

        for trip in combinations(range(K), 3):
            tr = list(trip)
            N_s = ps[tr, :3]
            smin = np.linalg.svd(N_s, compute_uv=False)[-1]
            if smin < c.corner_min_singular:
                continue
            xs = np.linalg.solve(N_s, ps[tr, 3])
            xt = np.linalg.solve(pt[tr, :3], pt[tr, 3])
            # a corner only where the three rectangles actually meet
            if np.max(np.linalg.norm(centres_s[tr] - xs, axis=1)
                      - 0.5 * np.array([np.hypot(*src[matches[k][0]].extent) for k in tr])) \
                    > c.corner_max_distance_m:
                continue
            pts_s.append(xs)
            pts_t.append(xt)
            w.append(smin ** 2 / (3.0 * np.max(s_d[tr]) ** 2))
        if pts_s:
            kw.update(points_source=np.array(pts_s), points_target=np.array(pts_t),
                      point_weights=np.array(w))
    return ConjugateFeatures(**kw), [src[i].points for i, _, _ in matches]


def align_clouds(points_source: np.ndarray, points_target: np.ndarray,
                 config: AlignConfig | None = None,
                 thresholds: QualityThresholds | None = None) -> AlignResult:
    """Align two clouds by conjugate features, no initial guess (see the module docstring).

    Raises :class:`SimilarityError` when too few conjugate features are found.
    """
    c = config or AlignConfig()
    src = np.asarray(points_source, float).reshape(-1, 3)
    tgt = np.asarray(points_target, float).reshape(-1, 3)
    src = src[np.all(np.isfinite(src), axis=1)]
    tgt = tgt[np.all(np.isfinite(tgt), axis=1)]
    if len(src) < 100 or len(tgt) < 100:
        raise SimilarityError("too_few_points", f"{len(src)} source, {len(tgt)} target")
    # work near the origin (UTM-sized coordinates): one common offset for both clouds
    o = np.round(src.mean(axis=0), 0)
    src, tgt = src - o, tgt - o
    T_coarse, fitness = coarse_align(src, tgt, c)
    LOG.info("coarse alignment fitness %.3f", fitness)
    planes_s = extract_planes(src, c)
    planes_t = extract_planes(tgt, c)
    LOG.info("planes: %d source, %d target", len(planes_s), len(planes_t))
    T = T_coarse
    feats, plane_pts, res = None, None, None
    for ang, off in zip(c.match_angle_deg, c.match_offset_m):
        matches = match_planes(planes_s, planes_t, T, ang, off, c.overlap_slack_m)
        if res is not None:  # a good transform: conjugate patches, not whole planes
            f, pp = conjugate_features(*overlap_planes(planes_s, planes_t, matches, T, c), c)
        else:
            f, pp = conjugate_features(planes_s, planes_t, matches, c)
        try:
            r = estimate_similarity(f, fix_scale=c.fix_scale)
        except SimilarityError as err:
            if res is None and ang == c.match_angle_deg[-1]:
                raise
            LOG.warning("closed form with %d plane matches failed: %s", len(matches), err)
            continue
        res, feats, plane_pts = r, f, pp
        T = r.T_target_source
    if res is None:
        raise SimilarityError("no_solution", "no conjugate feature set determined the transform")
    q = registration_quality(feats, T, plane_points_source=plane_pts, thresholds=thresholds)
    shift = np.eye(4)
    shift[:3, 3] = o
    unshift = np.eye(4)
    unshift[:3, 3] = -o
    return AlignResult(
        T_target_source=shift @ T @ unshift, scale=res.scale, q_a=q.q_a, q_r=q.q_r,
        regime=q.regime, regime_text=q.text, n_planes=len(feats.planes_source),
        n_lines=len(feats.lines_source), n_points=len(feats.points_source),
        T_coarse=shift @ T_coarse @ unshift, coarse_fitness=fitness)
