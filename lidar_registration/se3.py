"""SE(3) helpers: the one pose-interpolation mechanism of the package.

Both the georeference node (pose at each point's own time) and the motion
correction node (deskew to a target time) use :class:`PoseTrajectory` and
:func:`se3_fraction`, so there is one interpolation mechanism with two callers.

Conventions: ``T_a_b`` is a 4x4 matrix mapping frame-b coordinates into frame a.
Rotations are scipy ``Rotation`` objects; attitude is interpolated on SO(3)
(``Slerp``), never through Euler angles; translation linearly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "make_T",
    "invert_T",
    "apply_T",
    "se3_log",
    "se3_exp",
    "se3_fraction",
    "PoseTrajectory",
    "rotation_angle_deg",
]


def make_T(rotation: Rotation | np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build 4x4 ``T`` (or ``(N, 4, 4)``) from a rotation and a translation."""
    R = rotation.as_matrix() if isinstance(rotation, Rotation) else np.asarray(rotation)
    t = np.asarray(translation, dtype=float)
    if R.ndim == 2:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t
        return T
    T = np.tile(np.eye(4), (R.shape[0], 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them)."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def apply_T(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T @ p`` for (N, 3) points; ``T`` is (4, 4) or per-point (N, 4, 4)."""
    points = np.asarray(points, dtype=float)
    T = np.asarray(T, dtype=float)
    if T.ndim == 2:
        return points @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]


def _skew(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1] = -w[..., 2]
    S[..., 0, 2] = w[..., 1]
    S[..., 1, 0] = w[..., 2]
    S[..., 1, 2] = -w[..., 0]
    S[..., 2, 0] = -w[..., 1]
    S[..., 2, 1] = w[..., 0]
    return S


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian V(phi) for rotation vectors (..., 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _skew(phi)
    K2 = K @ K
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * K2


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist ``xi = (rho, phi)`` (6,) with ``T = exp(xi^)``; phi is the rotation vector."""
    T = np.asarray(T, dtype=float)
    phi = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    V = _left_jacobian(phi)
    rho = np.linalg.solve(V, T[:3, 3])
    return np.concatenate([rho, phi])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """``exp`` of twists (..., 6) -> transforms (..., 4, 4). Vectorised."""
    xi = np.asarray(xi, dtype=float)
    rho = xi[..., :3]
    phi = xi[..., 3:]
    R = Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))
    V = _left_jacobian(phi)
    t = np.einsum("...ij,...j->...i", V, rho)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_fraction(M: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """``C_i = exp(f_i * log(M))`` for each fraction ``f_i``: (N,) -> (N, 4, 4).

    This is the Lie-group motion-correction step of the methods (section 2):
    a point measured ``f`` of the way through the motion ``M`` is moved by the
    matching fraction of ``M`` along the geodesic.
    """
    xi = se3_log(M)
    f = np.asarray(fractions, dtype=float)
    return se3_exp(f[..., None] * xi)


def rotation_angle_deg(R: np.ndarray | Rotation) -> float:
    """Rotation angle of a rotation matrix / Rotation, in degrees."""
    rot = R if isinstance(R, Rotation) else Rotation.from_matrix(np.asarray(R)[:3, :3])
    return float(np.degrees(np.linalg.norm(rot.as_rotvec())))


@dataclass
class PoseTrajectory:
    """A time-sorted trajectory ``T_ref_body(t)`` with SO(3) Slerp + linear interpolation.

    ``stamps_ns`` int64 (strictly increasing), ``rotations`` (Rotation of len N),
    ``translations`` (N, 3). ``interpolate`` is vectorised over query times and
    refuses to extrapolate (returns a validity mask), because a pose outside the
    known span is not a pose.
    """

    stamps_ns: np.ndarray
    rotations: Rotation
    translations: np.ndarray

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64)
        self.translations = np.asarray(self.translations, dtype=float).reshape(-1, 3)
        n = len(self.stamps_ns)
        if n == 0 or len(self.rotations) != n or len(self.translations) != n:
            raise ValueError("PoseTrajectory needs equal, non-zero numbers of stamps/poses")
        if n > 1 and np.any(np.diff(self.stamps_ns) <= 0):
            raise ValueError("PoseTrajectory stamps must be strictly increasing")
        self._t0 = int(self.stamps_ns[0])
        self._times_s = (self.stamps_ns - self._t0) * 1e-9
        self._slerp = Slerp(self._times_s, self.rotations) if n > 1 else None

    @classmethod
    def from_matrices(cls, stamps_ns: np.ndarray, T_ref_body: np.ndarray) -> PoseTrajectory:
        T = np.asarray(T_ref_body, dtype=float)
        return cls(stamps_ns, Rotation.from_matrix(T[:, :3, :3]), T[:, :3, 3])

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def start_ns(self) -> int:
        return int(self.stamps_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.stamps_ns[-1])

    def covers(self, query_ns: np.ndarray) -> np.ndarray:
        q = np.asarray(query_ns, dtype=np.int64)
        return (q >= self.stamps_ns[0]) & (q <= self.stamps_ns[-1])

    def interpolate(self, query_ns: np.ndarray) -> tuple[Rotation, np.ndarray, np.ndarray]:
        """Poses at ``query_ns``: ``(rotations, translations (N, 3), valid (N,) bool)``.

        Queries outside the span are clamped to the end poses and flagged invalid.
        """
        q = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
        valid = self.covers(q)
        if self._slerp is None:
            n = len(q)
            return (
                Rotation.from_quat(np.tile(self.rotations.as_quat(), (n, 1))),
                np.tile(self.translations[0], (n, 1)),
                valid,
            )
        qs = np.clip((q - self._t0) * 1e-9, self._times_s[0], self._times_s[-1])
        rot = self._slerp(qs)
        idx = np.clip(np.searchsorted(self._times_s, qs, side="right") - 1, 0,
                      len(self._times_s) - 2)
        t0 = self._times_s[idx]
        t1 = self._times_s[idx + 1]
        w = ((qs - t0) / (t1 - t0))[:, None]
        trans = self.translations[idx] * (1.0 - w) + self.translations[idx + 1] * w
        return rot, trans, valid

    def interpolate_T(self, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_ref_body (N, 4, 4), valid)`` at the query times."""
        rot, trans, valid = self.interpolate(query_ns)
        return make_T(rot, trans), valid

    def pose_T(self, stamp_ns: int) -> np.ndarray:
        """Single 4x4 pose (clamped to the span)."""
        T, _ = self.interpolate_T(np.array([stamp_ns]))
        return T[0]

    def transform_points(self, query_ns: np.ndarray, points_body: np.ndarray,
                         T_body_sensor: np.ndarray | None = None,
                         ) -> tuple[np.ndarray, np.ndarray]:
        """``p_ref = T_ref_body(t_i) @ T_body_sensor @ p_sensor`` per point, vectorised.

        Returns ``(points_ref (N, 3), valid (N,))``.
        """
        pts = np.asarray(points_body, dtype=float)
        if T_body_sensor is not None:
            pts = apply_T(T_body_sensor, pts)
        rot, trans, valid = self.interpolate(query_ns)
        return rot.apply(pts) + trans, valid
