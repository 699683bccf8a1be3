"""Conjugate features between two datasets and their registration (METHODS.md section 4).

Pipeline of :func:`align_clouds` (no initial guess needed):

1. Coarse alignment with no guess: the conjugate-plane closed form
   (:func:`plane_initialiser`: plane triples, then the weighted closed form), or, when its
   inlier fraction is low, open3d FPFH features + RANSAC (``coarse_align``) if better --
   only to bootstrap the feature correspondences.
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
    "PlaneInitConfig",
    "PointGroup",
    "align_clouds",
    "coarse_align",
    "conjugate_features",
    "extract_planes",
    "extract_point_groups",
    "match_planes",
    "match_point_groups",
    "plane_initialiser",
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
    use_groups: bool = True           # point groups (poles, objects) as conjugate features
    group_eps_m: float = 0.6          # DBSCAN radius of the off-plane points
    group_min_points: int = 15
    group_max_size_m: float = 12.0    # larger clusters are not one object
    group_linear_ratio: float = 10.0  # lambda_1 / lambda_2 above: linear (pole)
    group_match_m: tuple[float, ...] = (1.5, 0.3, 0.15)   # per round, as match_offset_m
    plane_init_accept: float = 0.6    # plane closed-form inlier fraction enough (no FPFH)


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
    n_groups: int = 0          # matched point groups (their lines / points are counted above)
    coarse_method: str = "fpfh"  # "planes" (conjugate-plane closed form) or "fpfh"

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        d = dataclasses.asdict(self)
        d["T_target_source"] = self.T_target_source.tolist()
        d["T_coarse"] = self.T_coarse.tolist()
        return d



def greedy_pairs(score: np.ndarray) -> list[tuple[int, int]]:
    """One-to-one pairs (row, col) by increasing finite ``score``, each row and column
    used once (greedy: the best pair first)."""
    pairs: list[tuple[int, int]] = []
    used_r: set[int] = set()
    used_c: set[int] = set()
    for flat in np.argsort(score, axis=None):
        i, j = (int(v) for v in np.unravel_index(flat, score.shape))
        if not np.isfinite(score[i, j]):
            break
        if i in used_r or j in used_c:
            continue
        used_r.add(i)
        used_c.add(j)
        pairs.append((i, j))
    return pairs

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
    return [(i, j, 1.0 if dot[i, j] >= 0 else -1.0) for i, j in greedy_pairs(score)]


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


@dataclasses.dataclass
class PointGroup:
    """A compact non-planar cluster (pole, object) and the eigen-analysis of its tensor.

    ``axes`` columns: eigenvectors of the scatter (major first), ``eigenvalues``
    descending; a *linear* group (pole, trunk, post) has ``eigenvalues[0] >= ratio *
    eigenvalues[1]``: its major eigenvector is its conjugate direction (a conjugate line
    through the centroid); a compact one gives its centroid as a conjugate point.
    """

    centroid: np.ndarray
    axes: np.ndarray
    eigenvalues: np.ndarray
    n_points: int
    linear: bool


def extract_point_groups(points: np.ndarray, planes: list[PlaneFeature],
                         config: AlignConfig | None = None) -> list[PointGroup]:
    """Point groups of a cloud: clusters (open3d DBSCAN) of the points on no plane."""
    c = config or AlignConfig()
    pts = voxel_downsample(np.asarray(points, float), c.plane_voxel_m)
    on = np.zeros(len(pts), bool)
    for p in planes:
        rel = pts - p.center
        on |= (np.abs(rel @ p.normal) < 0.15) \
            & (np.abs(rel @ p.axis_u) <= 0.5 * p.extent[0] + 0.3) \
            & (np.abs(rel @ p.axis_v) <= 0.5 * p.extent[1] + 0.3)
    rest = pts[~on]
    if len(rest) < c.group_min_points:
        return []
    labels = np.asarray(_o3d_cloud(rest).cluster_dbscan(c.group_eps_m, c.group_min_points))
    if labels.max(initial=-1) < 0:
        return []
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(labels.max() + 2))
    out = []
    for k in range(labels.max() + 1):
        q = rest[order[bounds[k]:bounds[k + 1]]]
        if len(q) < c.group_min_points or np.ptp(q, axis=0).max() > c.group_max_size_m:
            continue
        mu = q.mean(axis=0)
        vals, vecs = np.linalg.eigh(np.cov((q - mu).T))
        vals, vecs = vals[::-1], vecs[:, ::-1]
        out.append(PointGroup(centroid=mu, axes=vecs, eigenvalues=np.maximum(vals, 0.0),
                              n_points=len(q),
                              linear=bool(vals[0] >= c.group_linear_ratio * max(vals[1],
                                                                                1e-9))))
    return out


def match_point_groups(src: list[PointGroup], tgt: list[PointGroup],
                       T_target_source: np.ndarray, max_distance_m: float,
                       max_angle_deg: float = 10.0) -> list[tuple[int, int]]:
    """One-to-one matches (i_source, j_target) of point groups under a transform: same
    kind (linear / compact), mapped centroid within ``max_distance_m`` (for linear groups
    measured across the axis), axes of linear groups within ``max_angle_deg``, sizes
    (sqrt of the eigenvalues) within a factor 2."""
    if not src or not tgt:
        return []
    sR = T_target_source[:3, :3]
    R = sR / np.cbrt(np.linalg.det(sR))
    cs = apply_similarity(T_target_source, np.array([g.centroid for g in src]))
    ct = np.array([g.centroid for g in tgt])
    a_s = np.array([g.axes[:, 0] for g in src]) @ R.T
    a_t = np.array([g.axes[:, 0] for g in tgt])
    lin_s = np.array([g.linear for g in src])
    lin_t = np.array([g.linear for g in tgt])
    size_s = np.sqrt(np.array([g.eigenvalues for g in src]))
    size_t = np.sqrt(np.array([g.eigenvalues for g in tgt]))
    d = cs[:, None, :] - ct[None, :, :]
    cosang = np.abs(a_s @ a_t.T)
    across = np.linalg.norm(d - np.einsum("ijc,jc->ij", d, a_t)[:, :, None] * a_t[None], axis=2)
    dist = np.where(lin_s[:, None], across, np.linalg.norm(d, axis=2))
    ratio = np.maximum(size_s[:, None, :], 1e-3) / np.maximum(size_t[None, :, :], 1e-3)
    ok = (lin_s[:, None] == lin_t[None, :]) & (dist <= max_distance_m) \
        & np.all((ratio < 2.0) & (ratio > 0.5), axis=2)
    ok &= ~lin_s[:, None] | (cosang >= np.cos(np.radians(max_angle_deg)))
    return greedy_pairs(np.where(ok, dist, np.inf))


def group_features(src: list[PointGroup], tgt: list[PointGroup],
                   matches: list[tuple[int, int]], T_target_source: np.ndarray,
                   config: AlignConfig | None = None) -> dict:
    """ConjugateFeatures keyword arrays of matched point groups: linear groups give a
    conjugate line (centroid, major eigenvector; direction weight from the eigenvalue
    ratio), compact ones a conjugate point (weight from the centroid's spread)."""
    c = config or AlignConfig()
    sR = T_target_source[:3, :3]
    R = sR / np.cbrt(np.linalg.det(sR))
    lines_s, lines_t, w_dir, w_pt, pts_s, pts_t, w_p = [], [], [], [], [], [], []
    for i, j in matches:
        gs, gt = src[i], tgt[j]
        if gs.linear:
            a_s, a_t = gs.axes[:, 0], gt.axes[:, 0]
            if (R @ a_s) @ a_t < 0:
                a_t = -a_t
            lines_s.append(np.r_[gs.centroid, a_s])
            lines_t.append(np.r_[gt.centroid, a_t])
            # direction: sigma ~ sqrt(lambda_2 / (n lambda_1)); across the axis: the
            # centroid's spread; both with floors
            s_a = np.hypot(np.sqrt(gs.eigenvalues[1] / (gs.n_points * gs.eigenvalues[0])),
                           np.sqrt(gt.eigenvalues[1] / (gt.n_points * gt.eigenvalues[0])))
            s_p = np.hypot(np.sqrt(gs.eigenvalues[1] / gs.n_points),
                           np.sqrt(gt.eigenvalues[1] / gt.n_points))
            w_dir.append(1.0 / max(s_a, c.normal_sigma_floor_rad * 10) ** 2)
            w_pt.append(1.0 / max(s_p, c.offset_sigma_floor_m * 4) ** 2)
        else:
            pts_s.append(gs.centroid)
            pts_t.append(gt.centroid)
            s_p = np.sqrt(gs.eigenvalues.sum() / gs.n_points + gt.eigenvalues.sum()
                          / gt.n_points)
            w_p.append(1.0 / max(s_p, c.offset_sigma_floor_m * 4) ** 2)
    out = {}
    if lines_s:
        out.update(lines_source=np.array(lines_s), lines_target=np.array(lines_t),
                   line_direction_weights=np.array(w_dir), line_point_weights=np.array(w_pt))
    if pts_s:
        out.update(points_source=np.array(pts_s), points_target=np.array(pts_t),
                   point_weights=np.array(w_p))
    return out


def _with_groups(f: ConjugateFeatures, extra: dict) -> ConjugateFeatures:
    """``f`` with the point-group features appended."""
    if not extra:
        return f
    kw = {name: getattr(f, name) for name in (
        "points_source", "points_target", "point_weights", "vectors_source", "vectors_target",
        "vector_weights", "planes_source", "planes_target", "plane_normal_weights",
        "plane_offset_weights", "lines_source", "lines_target", "line_direction_weights",
        "line_point_weights")}
    for name, value in extra.items():
        kw[name] = np.concatenate([kw[name], value]) if len(kw[name]) else value
    return ConjugateFeatures(**kw)


@dataclasses.dataclass(frozen=True)
class PlaneInitConfig:
    """Parameters of :func:`plane_initialiser` (closed-form initial pose from plane triples)."""

    max_planes: int = 12              # largest planes of each cloud used for hypotheses
    min_singular: float = 0.3         # a triple's normals must span 3-D (smallest sing. value)
    angle_tol_deg: float = 4.0        # pairwise normal angles of conjugate triples agree
    score_points: int = 300           # source points scoring each hypothesis ...
    score_distance_m: float = 0.5     # ... inliers within this of the target
    max_triples: int = 120            # best-supported well-conditioned triples per cloud
    max_hypotheses: int = 40000       # triple pairs (each with its sign choices)
    max_scored: int = 200             # best pre-scored hypotheses scored on the points
    max_prior_angle_deg: float | None = None   # with a prior: hypotheses within these of it
    max_prior_offset_m: float | None = None
    refine_angle_deg: float = 2.0     # plane matching gates of the weighted closed form
    refine_offset_m: float = 0.3


def _triples(planes: list[PlaneFeature], min_singular: float) -> np.ndarray:
    """(M, 3) index triples of planes whose normals span 3-D."""
    from itertools import combinations

    if len(planes) < 3:
        return np.zeros((0, 3), np.int64)
    tri = np.array(list(combinations(range(len(planes)), 3)), np.int64)
    N = np.array([p.normal for p in planes])[tri]                        # (M, 3, 3)
    smin = np.linalg.svd(N, compute_uv=False)[:, -1]
    tri = tri[smin >= min_singular]
    # best supported first (their planes are the likeliest to be in both clouds)
    support = np.array([len(p.points) for p in planes], float)
    return tri[np.argsort(-np.log(support[tri]).sum(axis=1), kind="stable")]


def plane_initialiser(points_source: np.ndarray, points_target: np.ndarray,
                      T_prior: np.ndarray | None = None, config: PlaneInitConfig | None = None,
                      align_config: AlignConfig | None = None,
                      planes: tuple[list, list] | None = None) -> tuple[np.ndarray, float, int]:
    """Initial ``T_target_source`` with no (or a poor) pose prior from conjugate planes.

    Planes of both clouds (online EM map, :func:`extract_planes`); hypotheses from
    conjugate plane triples (normals spanning 3-D; pairwise normal angles agree; each sign
    choice): rotation by the closed form on the three normals, translation from the three
    offsets; each hypothesis is scored by the fraction of source points within
    ``score_distance_m`` of the target; the best one is refined by the weighted closed form
    (:func:`estimate_similarity`, rigid) on all planes it matches. With ``T_prior`` and
    ``max_prior_*`` set, only hypotheses near the prior are considered.

    Returns ``(T_target_source, inlier fraction, planes matched)``; the identity / prior
    and 0.0 when fewer than three well-conditioned planes exist in either cloud.
    """
    c = config or PlaneInitConfig()
    ac = align_config or AlignConfig(min_plane_support=60, min_plane_extent_m=1.5)
    src = np.asarray(points_source, float).reshape(-1, 3)
    tgt = np.asarray(points_target, float).reshape(-1, 3)
    fallback = (np.eye(4) if T_prior is None else np.asarray(T_prior, float).copy(), 0.0, 0)
    if len(src) < 50 or len(tgt) < 50:
        return fallback
    ps, pt = planes if planes is not None else (extract_planes(src, ac), extract_planes(tgt, ac))
    ps = sorted(ps, key=lambda p: -len(p.points))[:c.max_planes]
    pt = sorted(pt, key=lambda p: -len(p.points))[:c.max_planes]
    tri_s = _triples(ps, c.min_singular)[:c.max_triples]
    tri_t = _triples(pt, c.min_singular)[:c.max_triples]
    if len(tri_s) == 0 or len(tri_t) == 0:
        return fallback
    perms = np.array([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])
    tri_t = tri_t[:, perms].reshape(-1, 3)                       # ordered target triples
    Ns, Ds = np.array([p.normal for p in ps]), np.array([p.offset for p in ps])
    Nt, Dt = np.array([p.normal for p in pt]), np.array([p.offset for p in pt])
    pairs = [(0, 1), (0, 2), (1, 2)]

    def cosines(N, tri):
        return np.stack([np.abs(np.einsum("mc,mc->m", N[tri[:, a]], N[tri[:, b]]))
                         for a, b in pairs], axis=1)

    cs, ct = cosines(Ns, tri_s), cosines(Nt, tri_t)
    ang_s, ang_t = np.degrees(np.arccos(np.clip(cs, 0, 1))), np.degrees(np.arccos(np.clip(ct, 0,
                                                                                         1)))
    ii, jj = np.nonzero(np.all(np.abs(ang_s[:, None, :] - ang_t[None, :, :])
                               <= c.angle_tol_deg, axis=2))
    if len(ii) == 0:
        return fallback
    if len(ii) > c.max_hypotheses:                 # best supported triple pairs first
        keep = np.argsort(ii + jj // len(perms), kind="stable")[:c.max_hypotheses]
        ii, jj = ii[keep], jj[keep]
    signs = np.array([[1, a, b] for a in (1, -1) for b in (1, -1)], float)
    signs = np.vstack([signs, -signs])                            # (8, 3)
    A = Ns[tri_s[ii]]                                             # (H, 3, 3) source normals
    B = Nt[tri_t[jj]]
    H, S = len(ii), len(signs)
    Bs = B[:, None, :, :] * signs[None, :, :, None]               # (H, 8, 3, 3)
    M = np.einsum("hkc,hskd->hscd", A, Bs)                        # sum_k a_k b_k^T
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(np.einsum("hsij,hsjk->hsik", U, Vt)))
    D = np.ones((H, S, 3))
    D[..., 2] = d
    R = np.einsum("hsji,hsj,hskj->hsik", Vt, D, U)                # R = V diag(1,1,d) U^T
    res = np.linalg.norm(np.einsum("hsij,hkj->hski", R, A) - Bs, axis=3).max(axis=2)
    ok = res <= 2.0 * np.sin(np.radians(c.angle_tol_deg))
    hh, ss = np.nonzero(ok)
    if len(hh) == 0:
        return fallback
    R = R[hh, ss]
    Bn = Bs[hh, ss]                                               # signed target normals
    b = Dt[tri_t[jj[hh]]] * signs[ss] - Ds[tri_s[ii[hh]]]         # (n_t . t) = d_t - d_s
    try:
        t = np.linalg.solve(Bn, b[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        return fallback
    if T_prior is not None:
        Tp = np.asarray(T_prior, float)
        near = np.ones(len(R), bool)
        if c.max_prior_angle_deg is not None:
            cosang = (np.einsum("hij,ij->h", R, Tp[:3, :3]) - 1.0) / 2.0
            near &= np.degrees(np.arccos(np.clip(cosang, -1, 1))) <= c.max_prior_angle_deg
        if c.max_prior_offset_m is not None:
            near &= np.linalg.norm(t - Tp[:3, 3], axis=1) <= c.max_prior_offset_m
        R, t = R[near], t[near]
        if len(R) == 0:
            return fallback
    # pre-score (cheap, all hypotheses): support of the source planes that land on a target
    # plane (normal, offset, centre inside its rectangle grown by the source's half size)
    sup = np.array([len(p.points) for p in ps], float)
    Cs = np.array([p.center for p in ps])
    Ct = np.array([p.center for p in pt])
    Ut = np.array([p.axis_u for p in pt])
    Vt_ = np.array([p.axis_v for p in pt])
    Ht = 0.5 * np.array([p.extent for p in pt])
    reach = 0.5 * np.array([np.hypot(*p.extent) for p in ps])
    cos_gate = np.cos(np.radians(2.0 * c.angle_tol_deg))
    pre = np.zeros(len(R))
    for a in range(0, len(R), 2000):
        Ra, ta = R[a:a + 2000], t[a:a + 2000]
        n_m = np.einsum("hij,kj->hki", Ra, Ns)                    # (h, Ks, 3)
        c_m = np.einsum("hij,kj->hki", Ra, Cs) + ta[:, None, :]
        ok_n = np.abs(np.einsum("hkc,lc->hkl", n_m, Nt)) >= cos_gate
        ok_d = np.abs(np.einsum("hkc,lc->hkl", c_m, Nt) - Dt) <= 3.0 * c.refine_offset_m
        rel = c_m[:, :, None, :] - Ct[None, None, :, :]           # (h, Ks, Kt, 3)
        ok_r = (np.abs(np.einsum("hklc,lc->hkl", rel, Ut)) <= Ht[:, 0] + reach[:, None]) \
            & (np.abs(np.einsum("hklc,lc->hkl", rel, Vt_)) <= Ht[:, 1] + reach[:, None])
        pre[a:a + 2000] = ((ok_n & ok_d & ok_r).any(axis=2) * sup).sum(axis=1)
    top = np.argsort(-pre, kind="stable")[:c.max_scored]
    R, t = R[top], t[top]
    # score: source points near the target
    tree = cKDTree(voxel_downsample(tgt, 0.5 * c.score_distance_m))
    rng = np.random.default_rng(ac.seed)
    sample = src[rng.choice(len(src), min(c.score_points, len(src)), replace=False)]
    score = np.zeros(len(R))
    for a in range(0, len(R), 500):                               # bounded memory
        moved = np.einsum("hij,nj->hni", R[a:a + 500], sample) + t[a:a + 500, None, :]
        dist, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=c.score_distance_m)
        score[a:a + 500] = (dist.reshape(len(moved), -1) < c.score_distance_m).mean(axis=1)
    best = int(np.argmax(score))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[best], t[best]
    matches = match_planes(ps, pt, T, c.refine_angle_deg, c.refine_offset_m, ac.overlap_slack_m)
    f, _ = conjugate_features(ps, pt, matches, ac)
    try:
        T_ref = estimate_similarity(f, fix_scale=True).T_target_source
    except SimilarityError as err:
        LOG.info("plane initialiser: closed-form refinement failed (%s), triple kept", err)
        return T, float(score[best]), len(matches)
    dist, _ = tree.query(sample @ T_ref[:3, :3].T + T_ref[:3, 3],
                         distance_upper_bound=c.score_distance_m)
    refined = float(np.mean(dist < c.score_distance_m))
    if refined < score[best]:    # e.g. a direction left free by the matched planes
        return T, float(score[best]), len(matches)
    return T_ref, refined, len(matches)


def _inlier_fraction(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, c: AlignConfig,
                     n: int = 300, distance_m: float = 0.5) -> float:
    """Fraction of ``n`` source points within ``distance_m`` of the target under ``T``
    (the score of :func:`plane_initialiser`)."""
    tree = cKDTree(voxel_downsample(tgt, 0.5 * distance_m))
    rng = np.random.default_rng(c.seed)
    sample = src[rng.choice(len(src), min(n, len(src)), replace=False)]
    d, _ = tree.query(sample @ T[:3, :3].T + T[:3, 3], distance_upper_bound=distance_m)
    return float(np.mean(d < distance_m))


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
    planes_s = extract_planes(src, c)
    planes_t = extract_planes(tgt, c)
    # coarse: the conjugate-plane closed form first (planes are at hand); FPFH + RANSAC only
    # when its inlier fraction is low, then the better of the two
    T_coarse, fitness, _ = plane_initialiser(src, tgt, planes=(planes_s, planes_t),
                                             align_config=c)
    coarse_method = "planes"
    if fitness < c.plane_init_accept:
        T_f, _ = coarse_align(src, tgt, c)
        f_f = _inlier_fraction(src, tgt, T_f, c)
        if f_f > fitness:
            T_coarse, fitness, coarse_method = T_f, f_f, "fpfh"
    LOG.info("coarse alignment (%s): inlier fraction %.3f", coarse_method, fitness)
    groups_s = extract_point_groups(src, planes_s, c) if c.use_groups else []
    groups_t = extract_point_groups(tgt, planes_t, c) if c.use_groups else []
    LOG.info("planes: %d source, %d target; point groups: %d, %d", len(planes_s),
             len(planes_t), len(groups_s), len(groups_t))
    T = T_coarse
    feats, plane_pts, res = None, None, None
    n_groups = 0
    for ang, off, g_off in zip(c.match_angle_deg, c.match_offset_m, c.group_match_m):
        matches = match_planes(planes_s, planes_t, T, ang, off, c.overlap_slack_m)
        if res is not None:  # a good transform: conjugate patches, not whole planes
            f, pp = conjugate_features(*overlap_planes(planes_s, planes_t, matches, T, c), c)
        else:
            f, pp = conjugate_features(planes_s, planes_t, matches, c)
        gm = match_point_groups(groups_s, groups_t, T, g_off)
        f = _with_groups(f, group_features(groups_s, groups_t, gm, T, c))
        n_groups = len(gm)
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
        T_coarse=shift @ T_coarse @ unshift, coarse_fitness=fitness, n_groups=n_groups,
        coarse_method=coarse_method)
