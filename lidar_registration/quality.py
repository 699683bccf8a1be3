"""Registration quality indexes q_a and q_r (METHODS.md section 4).

- Absolute consistency ``q_a = sqrt(sum ||v_i||^2 / n)``: ``v_i`` the post-fit residual of
  conjugate point i (``x'_i - T x_i``), or, for a point on a pair of conjugate planes, the
  vector between its projections on the two planes (the registered source plane and the
  target plane).
- Relative similarity ``q_r = sqrt(sum theta_k^2 / m)``: ``theta_k`` the angle (radians)
  between conjugate vectors (directions, normals, eigenvectors) after registration.

The four regimes (positional residuals alone hide geometric dissimilarity):

======================  =======================================================
``consistent``          moderate (or good) q_a and good q_r: registration accepted
``both_moderate``       q_a moderate but q_r not good: geometry differs / local rotation
``poor_position``       poor q_a, good q_r: shapes agree, positions do not (offset,
                        wrong correspondences along a repetitive structure)
``both_poor``           registration failed or the datasets differ
======================  =======================================================
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lidar_registration.similarity import ConjugateFeatures, apply_similarity

__all__ = [
    "QualityThresholds",
    "RegistrationQuality",
    "angles_between",
    "interpret",
    "plane_projection_residuals",
    "q_a",
    "q_r",
    "registration_quality",
    "scan_to_map_quality",
]


def angles_between(a: np.ndarray, b: np.ndarray, axial: bool = False) -> np.ndarray:
    """Angles (rad) between rows of a and b via atan2(|a x b|, a . b) (exact near 0).

    ``axial=True`` treats the vectors as sign-free axes (angle in [0, pi/2]).
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    dot = np.einsum("ij,ij->i", a, b)
    if axial:
        dot = np.abs(dot)
    return np.arctan2(cross, dot)


def q_a(residuals: np.ndarray) -> float:
    """RMS length of (n, 3) residual vectors; NaN when n = 0."""
    v = np.asarray(residuals, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        return float("nan")
    return float(np.sqrt(np.einsum("ij,ij->", v, v) / len(v)))


def q_r(angles_rad: np.ndarray) -> float:
    """RMS of the angles (rad); NaN when m = 0."""
    th = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    if len(th) == 0:
        return float("nan")
    return float(np.sqrt(th @ th / len(th)))


def plane_projection_residuals(
    points: np.ndarray, plane_a: np.ndarray, plane_b: np.ndarray
) -> np.ndarray:
    """Vectors between the projections of points on plane a and on plane b.

    ``points`` (n, 3), planes ``[nx, ny, nz, d]`` with ``n . x = d`` as (4,) or (n, 4).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pa = np.broadcast_to(np.asarray(plane_a, dtype=np.float64), (len(p), 4))
    pb = np.broadcast_to(np.asarray(plane_b, dtype=np.float64), (len(p), 4))
    na = pa[:, :3] / np.linalg.norm(pa[:, :3], axis=1, keepdims=True)
    nb = pb[:, :3] / np.linalg.norm(pb[:, :3], axis=1, keepdims=True)
    da = pa[:, 3] / np.linalg.norm(pa[:, :3], axis=1)
    db = pb[:, 3] / np.linalg.norm(pb[:, :3], axis=1)
    proj_a = p - (np.einsum("ij,ij->i", na, p) - da)[:, None] * na
    proj_b = p - (np.einsum("ij,ij->i", nb, p) - db)[:, None] * nb
    return proj_b - proj_a


def transform_planes(T_target_source: np.ndarray, planes_source: np.ndarray) -> np.ndarray:
    """Planes ``[n, d]`` (n . x = d) mapped through the similarity ``x' = s R x + t``."""
    planes = np.asarray(planes_source, dtype=np.float64).reshape(-1, 4)
    sR = T_target_source[:3, :3]
    s = np.cbrt(np.linalg.det(sR))
    R = sR / s
    n = planes[:, :3] @ R.T
    d = s * planes[:, 3] + n @ T_target_source[:3, 3]
    return np.hstack([n, d[:, None]])


@dataclasses.dataclass(frozen=True)
class QualityThresholds:
    """Regime thresholds: q_a (m) acceptable up to ``q_a_poor_m``; q_r (rad) good up to
    ``q_r_good_rad``."""

    q_a_poor_m: float = 0.10
    q_r_good_rad: float = float(np.deg2rad(0.1))


_REGIMES = {
    (False, True): (
        "consistent", "moderate q_a and good q_r: positions and geometry agree"),
    (False, False): (
        "both_moderate",
        "q_a acceptable but q_r not good: the residuals hide a geometric dissimilarity"),
    (True, True): (
        "poor_position",
        "poor q_a, good q_r: shapes agree but positions do not (offset or mismatch)"),
    (True, False): ("both_poor", "both poor: registration failed or the datasets differ"),
}


def interpret(qa: float, qr: float, thresholds: QualityThresholds | None = None) -> dict:
    """The four-regime interpretation of (q_a, q_r): ``{"regime": code, "text": ...}``."""
    th = thresholds or QualityThresholds()
    poor_a = not (np.isfinite(qa) and qa <= th.q_a_poor_m)
    good_r = bool(np.isfinite(qr) and qr <= th.q_r_good_rad)
    code, text = _REGIMES[(poor_a, good_r)]
    return {"regime": code, "text": text}


@dataclasses.dataclass(frozen=True)
class RegistrationQuality:
    """q_a (m), q_r (rad), their counts n and m, and the regime."""

    q_a: float
    q_r: float
    n: int
    m: int
    regime: str
    text: str

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        return dataclasses.asdict(self)


def registration_quality(
    features: ConjugateFeatures,
    T_target_source: np.ndarray,
    plane_points_source: list[np.ndarray] | None = None,
    thresholds: QualityThresholds | None = None,
) -> RegistrationQuality:
    """q_a and q_r of a registration from its conjugate features.

    ``plane_points_source[k]``: points (source frame) on source plane k; each contributes
    the vector between its projections on the registered source plane and target plane k.
    Conjugate points contribute ``x'_i - T x_i``; line points the perpendicular part.
    Vectors, plane normals and line directions contribute their angles to q_r.
    """
    f = features
    T = np.asarray(T_target_source, dtype=np.float64)
    sR = T[:3, :3]
    R = sR / np.cbrt(np.linalg.det(sR))
    residuals = [f.points_target - apply_similarity(T, f.points_source)]
    if len(f.lines_source):
        l_tgt = f.lines_target[:, 3:]
        r = f.lines_target[:, :3] - apply_similarity(T, f.lines_source[:, :3])
        residuals.append(r - np.einsum("ij,ij->i", r, l_tgt)[:, None] * l_tgt)
    if plane_points_source is not None and len(f.planes_source):
        planes_reg = transform_planes(T, f.planes_source)
        for k, pts in enumerate(plane_points_source):
            if pts is None or len(pts) == 0:
                continue
            residuals.append(
                plane_projection_residuals(apply_similarity(T, pts), planes_reg[k],
                                           f.planes_target[k])
            )
    v = np.vstack(residuals)
    src, tgt, _ = f.all_vectors()
    theta = angles_between(src @ R.T, tgt)
    qa, qr = q_a(v), q_r(theta)
    regime = interpret(qa, qr, thresholds)
    return RegistrationQuality(q_a=qa, q_r=qr, n=len(v), m=len(theta), **regime)


def scan_to_map_quality(points_registered: np.ndarray, normals_registered: np.ndarray,
                        points_target: np.ndarray, normals_target: np.ndarray,
                        inlier_m: float = 0.3,
                        thresholds: QualityThresholds | None = None) -> RegistrationQuality:
    """q_a / q_r of a scan-to-map registration from its point-to-plane correspondences.

    Each correspondence pairs a registered scan point (with the normal of its local plane
    in the scan, rotated into the map) with a map point and the map's local plane normal:
    conjugate local planes. ``v_i`` is the vector between the point's projections on the
    two planes (which, for a point on the registered scan plane, is its offset from the
    map plane along the map normal), ``theta_i`` the axial angle between the two normals.
    Correspondences farther than ``inlier_m`` from the map plane are outliers, not
    conjugate features, and are left out.
    """
    p = np.asarray(points_registered, np.float64).reshape(-1, 3)
    ns = np.asarray(normals_registered, np.float64).reshape(-1, 3)
    q = np.asarray(points_target, np.float64).reshape(-1, 3)
    nt = np.asarray(normals_target, np.float64).reshape(-1, 3)
    nt = nt / np.maximum(np.linalg.norm(nt, axis=1, keepdims=True), 1e-12)
    d = np.einsum("ij,ij->i", p - q, nt)
    keep = np.abs(d) <= inlier_m
    v = d[keep, None] * nt[keep]
    theta = angles_between(ns[keep], nt[keep], axial=True)
    qa, qr = q_a(v), q_r(theta)
    regime = interpret(qa, qr, thresholds) if np.isfinite(qa) and np.isfinite(qr) else \
        {"regime": "none", "text": "no conjugate features"}
    return RegistrationQuality(q_a=qa, q_r=qr, n=len(v), m=len(theta), **regime)
