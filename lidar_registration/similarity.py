"""Weighted closed-form 3D similarity from conjugate features (METHODS.md section 4).

Estimates ``x_target = s R x_source + t`` with no initial values and no iteration from
any mix of conjugate features:

- points (conjugate points, e.g. corners, pole feet, point-group centroids),
- vectors (unit direction vectors of lines, eigenvectors of point-group tensors),
- planes (unit normal ``n`` and offset ``d`` with ``n . x = d``),
- lines (unit direction ``l`` and a point on the line).

Each observation carries a scalar weight, the diagonal of the weight matrix ``W`` of the
stacked observations (use :func:`weight_from_covariance` to derive it from a covariance).

Steps (Han, Tserng, Lin):

1. Scale from conjugate point-difference vectors ``dx_i = x_i - c`` (``c`` the weighted
   centroid): ``s = sum w_i |dx'_i| |dx_i| / sum w_i |dx_i|^2``. Only point-derived vectors
   carry scale; ``fix_scale=True`` sets ``s = 1`` (rigid LiDAR data).
2. Rotation: all normalised conjugate vectors (point differences, line directions, plane
   normals, eigenvectors) are stacked as rows of ``dX`` and ``dX'``; ``R`` is the weighted
   orthogonal Procrustes solution from the SVD of ``dX^T W dX'`` with ``det R = +1``.
   A normalised point-difference vector gets the weight ``s w_i |dx_i| |dx'_i|``, which
   makes its term equal to the unnormalised least-squares term.
3. Translation: the weighted centroids of conjugate points after scale and rotation,
   ``t = c' - s R c``, generalised to a 3x3 linear solve when planes (offset equations
   ``n'.t = d' - s d``) and lines (the perpendicular part of ``p' - s R p - t``) also
   constrain it.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

LOG = logging.getLogger(__name__)

__all__ = [
    "ConjugateFeatures",
    "SimilarityError",
    "SimilarityResult",
    "apply_similarity",
    "estimate_similarity",
    "weight_from_covariance",
]


class SimilarityError(ValueError):
    """The conjugate features do not determine the transform (reason code + detail)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


#: smallest / largest eigenvalue of the translation normal equations below which the
#: translation counts as undetermined (an angle spread of ~0.5 deg)
TRANSLATION_MIN_EIG_RATIO = 1e-4


def _arr(x, cols: int) -> np.ndarray:
    a = np.asarray(x if x is not None else np.zeros((0, cols)), dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, cols))
    return a.reshape(-1, cols)


def _weights(w, n: int) -> np.ndarray:
    if w is None:
        return np.ones(n)
    w = np.asarray(w, dtype=np.float64).reshape(-1)
    if w.shape[0] != n:
        raise SimilarityError("bad_weights", f"{w.shape[0]} weights for {n} features")
    if np.any(~np.isfinite(w)) or np.any(w < 0):
        raise SimilarityError("bad_weights", "weights must be finite and >= 0")
    return w


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


@dataclasses.dataclass
class ConjugateFeatures:
    """Conjugate features between a source and a target dataset (row i pairs with row i).

    Attributes (all ``float64``; empty arrays allowed):
        points_source, points_target: (N, 3) conjugate points.
        point_weights: (N,) weights (inverse variance, e.g. 1 / sigma^2 per axis).
        vectors_source, vectors_target: (M, 3) conjugate direction vectors (normalised here;
            line directions, point-group eigenvectors). Signs must agree.
        vector_weights: (M,) weights (1 / sigma_angle^2, radians).
        planes_source, planes_target: (K, 4) ``[nx, ny, nz, d]`` with ``n . x = d``; the
            normals join the rotation, the offsets the translation.
        plane_normal_weights, plane_offset_weights: (K,) weights (1 / sigma_angle^2,
            1 / sigma_offset^2).
        lines_source, lines_target: (L, 6) ``[px, py, pz, lx, ly, lz]`` (point, direction).
        line_direction_weights, line_point_weights: (L,).
    """

    points_source: np.ndarray = None
    points_target: np.ndarray = None
    point_weights: np.ndarray = None
    vectors_source: np.ndarray = None
    vectors_target: np.ndarray = None
    vector_weights: np.ndarray = None
    planes_source: np.ndarray = None
    planes_target: np.ndarray = None
    plane_normal_weights: np.ndarray = None
    plane_offset_weights: np.ndarray = None
    lines_source: np.ndarray = None
    lines_target: np.ndarray = None
    line_direction_weights: np.ndarray = None
    line_point_weights: np.ndarray = None

    def __post_init__(self) -> None:
        self.points_source = _arr(self.points_source, 3)
        self.points_target = _arr(self.points_target, 3)
        self.vectors_source = _unit(_arr(self.vectors_source, 3))
        self.vectors_target = _unit(_arr(self.vectors_target, 3))
        self.planes_source = _arr(self.planes_source, 4).copy()
        self.planes_target = _arr(self.planes_target, 4).copy()
        self.lines_source = _arr(self.lines_source, 6).copy()
        self.lines_target = _arr(self.lines_target, 6).copy()
        for a, b, name in (
            (self.points_source, self.points_target, "points"),
            (self.vectors_source, self.vectors_target, "vectors"),
            (self.planes_source, self.planes_target, "planes"),
            (self.lines_source, self.lines_target, "lines"),
        ):
            if a.shape != b.shape:
                raise SimilarityError("shape_mismatch", f"{name}: {a.shape} vs {b.shape}")
            if not np.all(np.isfinite(a)) or not np.all(np.isfinite(b)):
                raise SimilarityError("non_finite", name)
        for planes in (self.planes_source, self.planes_target):
            norm = np.linalg.norm(planes[:, :3], axis=1)
            if np.any(norm <= 0):
                raise SimilarityError("zero_normal", "plane with zero normal")
            planes /= norm[:, None]
        for lines in (self.lines_source, self.lines_target):
            lines[:, 3:] = _unit(lines[:, 3:])
        self.point_weights = _weights(self.point_weights, len(self.points_source))
        self.vector_weights = _weights(self.vector_weights, len(self.vectors_source))
        k = len(self.planes_source)
        self.plane_normal_weights = _weights(self.plane_normal_weights, k)
        self.plane_offset_weights = _weights(self.plane_offset_weights, k)
        n_lines = len(self.lines_source)
        self.line_direction_weights = _weights(self.line_direction_weights, n_lines)
        self.line_point_weights = _weights(self.line_point_weights, n_lines)

    def all_vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every conjugate unit vector (vectors, plane normals, line directions) and weight."""
        src = np.vstack([self.vectors_source, self.planes_source[:, :3], self.lines_source[:, 3:]])
        tgt = np.vstack([self.vectors_target, self.planes_target[:, :3], self.lines_target[:, 3:]])
        w = np.concatenate(
            [self.vector_weights, self.plane_normal_weights, self.line_direction_weights]
        )
        return src, tgt, w

    def subset(self, **masks) -> ConjugateFeatures:
        """A copy keeping rows by boolean masks: ``points=, vectors=, planes=, lines=``."""
        groups = {
            "points": ("points_source", "points_target", "point_weights"),
            "vectors": ("vectors_source", "vectors_target", "vector_weights"),
            "planes": (
                "planes_source", "planes_target", "plane_normal_weights", "plane_offset_weights"
            ),
            "lines": (
                "lines_source", "lines_target", "line_direction_weights", "line_point_weights"
            ),
        }
        kwargs = {}
        for group, names in groups.items():
            mask = masks.get(group)
            for name in names:
                value = getattr(self, name)
                kwargs[name] = value if mask is None else value[np.asarray(mask, bool)]
        return ConjugateFeatures(**kwargs)


@dataclasses.dataclass(frozen=True)
class SimilarityResult:
    """``x_target = scale R x_source + t``; ``T_target_source`` = [[sR, t], [0, 1]] (4x4)."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    n_points: int
    n_vectors: int

    @property
    def T_target_source(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T


def weight_from_covariance(cov: np.ndarray) -> np.ndarray:
    """Scalar weight(s) from 3x3 covariance(s): ``3 / trace(cov)`` (isotropic inverse variance).

    ``cov`` is (3, 3) or (N, 3, 3); returns a float or (N,).
    """
    cov = np.asarray(cov, dtype=np.float64)
    tr = np.trace(cov, axis1=-2, axis2=-1)
    return 3.0 / np.maximum(tr, 1e-300)


def apply_similarity(T_target_source: np.ndarray, points_source: np.ndarray) -> np.ndarray:
    """Map (N, 3) points through a 4x4 similarity."""
    p = np.asarray(points_source, dtype=np.float64).reshape(-1, 3)
    return p @ T_target_source[:3, :3].T + T_target_source[:3, 3]


def _weighted_procrustes(src: np.ndarray, tgt: np.ndarray, w: np.ndarray) -> np.ndarray:
    """R minimising sum w ||tgt - R src||^2 (SVD of src^T W tgt, det R = +1)."""
    H = (src * w[:, None]).T @ tgt
    U, S, Vt = np.linalg.svd(H)
    if S[1] <= 1e-12 * max(S[0], 1e-300):
        raise SimilarityError(
            "rotation_degenerate", "conjugate vectors span fewer than two directions"
        )
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    return Vt.T @ D @ U.T


def estimate_similarity(features: ConjugateFeatures, fix_scale: bool = False) -> SimilarityResult:
    """Weighted closed-form similarity ``T_target_source`` from conjugate features.

    Raises :class:`SimilarityError` (``rotation_degenerate``, ``translation_degenerate``)
    when the features do not determine the transform.
    """
    f = features
    wp = f.point_weights
    n_pts = int(np.count_nonzero(wp > 0))
    have_points = n_pts > 0
    if have_points:
        c_src = (wp @ f.points_source) / wp.sum()
        c_tgt = (wp @ f.points_target) / wp.sum()
        dx_src = f.points_source - c_src
        dx_tgt = f.points_target - c_tgt
        len_src = np.linalg.norm(dx_src, axis=1)
        len_tgt = np.linalg.norm(dx_tgt, axis=1)
    else:
        len_src = len_tgt = np.zeros(0)

    # 1. scale from point-difference vectors
    scale = 1.0
    if not fix_scale:
        den = float(wp @ (len_src * len_src)) if have_points else 0.0
        if n_pts >= 2 and den > 0:
            scale = float(wp @ (len_src * len_tgt)) / den
        else:
            LOG.warning("scale needs >= 2 distinct conjugate points; fixing scale to 1")

    # 2. rotation from the stacked normalised vectors
    vec_src, vec_tgt, vec_w = f.all_vectors()
    if have_points:
        ok = (len_src > 0) & (len_tgt > 0)
        vec_src = np.vstack([vec_src, dx_src[ok] / len_src[ok, None]])
        vec_tgt = np.vstack([vec_tgt, dx_tgt[ok] / len_tgt[ok, None]])
        vec_w = np.concatenate([vec_w, scale * wp[ok] * len_src[ok] * len_tgt[ok]])
    if len(vec_src) < 2:
        raise SimilarityError("rotation_degenerate", f"{len(vec_src)} conjugate vectors")
    R = _weighted_procrustes(vec_src, vec_tgt, vec_w)

    # 3. translation: weighted normal equations A t = b
    A = np.zeros((3, 3))
    b = np.zeros(3)
    if have_points:
        A += wp.sum() * np.eye(3)
        b += wp.sum() * (c_tgt - scale * R @ c_src)
    if len(f.planes_source):
        m = f.planes_source[:, :3] @ R.T  # rotated source normals
        wo = f.plane_offset_weights
        # orient each rotated source normal like its target normal (sign of the offset)
        sgn = np.sign(np.einsum("ij,ij->i", m, f.planes_target[:, :3]))
        sgn[sgn == 0] = 1.0
        rhs = sgn * f.planes_target[:, 3] - scale * f.planes_source[:, 3]
        A += (m * wo[:, None]).T @ m
        b += (m * (wo * rhs)[:, None]).sum(axis=0)
    if len(f.lines_source):
        wl = f.line_point_weights
        l_tgt = f.lines_target[:, 3:]
        P = np.eye(3)[None] - l_tgt[:, :, None] * l_tgt[:, None, :]  # (L, 3, 3)
        r = f.lines_target[:, :3] - scale * f.lines_source[:, :3] @ R.T
        A += np.einsum("l,lij->ij", wl, P)
        b += np.einsum("l,lij,lj->i", wl, P, r)
    ev = np.linalg.eigvalsh(A) if np.any(A) else np.zeros(3)
    # a direction constrained only through tiny normal tilts (all normals and lines within
    # ~0.5 deg of a plane, e.g. ground + parallel facades: along-street translation) is
    # unconstrained in practice: the solve would amplify offset noise into metres
    if ev[0] <= TRANSLATION_MIN_EIG_RATIO * max(ev[-1], 1e-300):
        raise SimilarityError(
            "translation_degenerate", f"translation constraints rank-deficient (eig {ev})"
        )
    t = np.linalg.solve(A, b)
    return SimilarityResult(
        scale=scale, R=R, t=t, n_points=n_pts, n_vectors=int(np.count_nonzero(vec_w > 0))
    )
