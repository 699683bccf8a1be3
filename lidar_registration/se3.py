"""SE(3) helpers: the one pose-interpolation mechanism of the package.

Both the georeference node (pose at each point's own time) and the motion
correction node (deskew to a target time) use :class:`PoseTrajectory` and
:func:`se3_fraction`, so there is one interpolation mechanism with two callers.

Conventions: ``T_a_b`` is a 4x4 matrix mapping frame-b coordinates into frame a.
Rotations are scipy ``Rotation`` objects; attitude is interpolated on SO(3)
(``Slerp``), never through Euler angles; translation linearly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "PoseTrajectory",
    "apply_T",
    "invert_T",
    "make_T",
    "normalized_quat",
    "quat_apply",
    "quat_multiply",
    "quat_to_matrix",
    "rotation_angle_deg",
    "rotations_of_unit_quats",
    "se3_exp",
    "se3_fraction",
    "se3_fraction_apply",
    "se3_log",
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


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 * q2`` of scalar-last quaternions ``(..., 4)`` (scipy order)."""
    x1, y1, z1, w1 = np.moveaxis(np.asarray(q1, dtype=float), -1, 0)
    x2, y2, z2, w2 = np.moveaxis(np.asarray(q2, dtype=float), -1, 0)
    return np.stack([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ], axis=-1)


def quat_apply(quat: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Rotate ``(N, 3)`` points by unit scalar-last quaternions ``(N, 4)`` or ``(4,)``.

    ``p' = p + 2 w (v x p) + 2 v x (v x p)``, written on columns so that it runs
    several times faster than ``Rotation.apply`` on large clouds.
    """
    q = np.asarray(quat, dtype=float)
    p = np.asarray(points, dtype=float)
    vx, vy, vz, w = (q[..., 0], q[..., 1], q[..., 2], q[..., 3])
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    cx = 2.0 * (vy * pz - vz * py)
    cy = 2.0 * (vz * px - vx * pz)
    cz = 2.0 * (vx * py - vy * px)
    out = np.empty(np.broadcast_shapes(p.shape, q.shape[:-1] + (3,)))
    out[..., 0] = px + w * cx + (vy * cz - vz * cy)
    out[..., 1] = py + w * cy + (vz * cx - vx * cz)
    out[..., 2] = pz + w * cz + (vx * cy - vy * cx)
    return out


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Unit scalar-last quaternions ``(N, 4)`` -> rotation matrices ``(N, 3, 3)``, vectorised.

    The closed form on columns (no ``Rotation`` object); for unit quaternions it
    equals ``Rotation.from_quat(q).as_matrix()`` to float64 round-off.
    """
    q = np.asarray(quat, dtype=float).reshape(-1, 4)
    out = np.empty((12, len(q)))
    _quat_to_matrix_rows(q[:, 0], q[:, 1], q[:, 2], q[:, 3], out)
    return np.ascontiguousarray(out.reshape(3, 4, -1)[:, :3].transpose(2, 0, 1))


def _quat_to_matrix_rows(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray,
                         out: np.ndarray, work: np.ndarray | None = None) -> None:
    """Rotation matrices of unit quaternions into ``out`` (12, N): row ``4 i + j`` gets
    element ``(i, j)`` (the rotation block of component-major 3x4 transforms).

    ``work`` (>= (9, N)) holds the products (one allocation instead of a dozen
    temporaries: many short-lived large temporaries make glibc trim and re-fault the
    heap, several times slower than the arithmetic)."""
    n = len(x)
    if work is None:
        work = np.empty((9, n))
    x2, y2, z2, xx, yy, zz, xy, xz, yz = work[:9, :n]
    np.add(x, x, out=x2)
    np.add(y, y, out=y2)
    np.add(z, z, out=z2)
    np.multiply(x, x2, out=xx)
    np.multiply(y, y2, out=yy)
    np.multiply(z, z2, out=zz)
    np.multiply(x, y2, out=xy)
    np.multiply(x, z2, out=xz)
    np.multiply(y, z2, out=yz)
    # the w products go into the still free diagonal rows of out
    wx, wy, wz = out[0], out[5], out[10]
    np.multiply(w, x2, out=wx)
    np.multiply(w, y2, out=wy)
    np.multiply(w, z2, out=wz)
    np.subtract(xy, wz, out=out[1])
    np.add(xy, wz, out=out[4])
    np.add(xz, wy, out=out[2])
    np.subtract(xz, wy, out=out[8])
    np.subtract(yz, wx, out=out[6])
    np.add(yz, wx, out=out[9])
    np.add(yy, zz, out=out[0])
    np.subtract(1.0, out[0], out=out[0])
    np.add(xx, zz, out=out[5])
    np.subtract(1.0, out[5], out=out[5])
    np.add(xx, yy, out=out[10])
    np.subtract(1.0, out[10], out=out[10])


def _quat_of_matrix(R: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternion (4,) of one rotation matrix (Shepperd's method, as scipy,
    on Python floats: a single matrix costs microseconds instead of a ``Rotation``)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = \
        np.asarray(R, dtype=float)[:3, :3].tolist()
    tr = m00 + m11 + m22
    if tr >= m00 and tr >= m11 and tr >= m22:
        q = (m21 - m12, m02 - m20, m10 - m01, 1.0 + tr)
    elif m00 >= m11 and m00 >= m22:
        q = (1.0 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12)
    elif m11 >= m22:
        q = (m01 + m10, 1.0 + m11 - m00 - m22, m12 + m21, m02 - m20)
    else:
        q = (m02 + m20, m12 + m21, 1.0 + m22 - m00 - m11, m10 - m01)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array(q) / norm


def _quat_mul_cols(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product of (K, 4) and (4,) or (K, 4) quaternions (scalar-last)."""
    x1, y1, z1, w1 = q1[..., 0], q1[..., 1], q1[..., 2], q1[..., 3]
    x2, y2, z2, w2 = q2[..., 0], q2[..., 1], q2[..., 2], q2[..., 3]
    out = np.empty(np.broadcast_shapes(q1.shape, q2.shape))
    out[..., 0] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    out[..., 1] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    out[..., 2] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    out[..., 3] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    return out


def _rotvec_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Exact rotation-vector -> scalar-last quaternion, vectorised, stable near zero."""
    rv = np.asarray(rotvec, dtype=float)
    theta = np.sqrt(np.einsum("...i,...i->...", rv, rv))
    half = 0.5 * theta
    small = theta < 1e-6
    # sin(theta/2)/theta, with its Taylor series for tiny angles
    scale = np.where(small, 0.5 - theta**2 / 48.0,
                     np.sin(half) / np.where(small, 1.0, theta))
    q = np.empty(rv.shape[:-1] + (4,))
    q[..., :3] = rv * scale[..., None]
    q[..., 3] = np.cos(half)
    return q


def se3_fraction_apply(M: np.ndarray, fractions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``C_i @ p_i`` with ``C_i = exp(f_i * log(M))``, without forming N matrices.

    Exactly :func:`se3_fraction` followed by :func:`apply_T` per point, in closed
    form: with ``xi = (rho, phi) = log M``, ``theta_i = f_i |phi|`` and ``k`` the unit
    axis, the rotation is Rodrigues' formula about ``k`` and the translation is
    ``V(f_i phi) f_i rho = f_i rho + a_i f_i^2 (phi x rho) + b_i f_i^3 phi x (phi x rho)``.
    """
    xi = se3_log(M)
    rho, phi = xi[:3], xi[3:]
    f = np.asarray(fractions, dtype=float).reshape(-1)
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    ang = float(np.linalg.norm(phi))
    if ang < 1e-12:
        return p + f[:, None] * rho
    k = phi / ang
    theta = f * ang
    c = np.cos(theta)
    s = np.sin(theta)
    kxp = np.cross(k, p) if len(p) < 64 else np.column_stack((
        k[1] * p[:, 2] - k[2] * p[:, 1],
        k[2] * p[:, 0] - k[0] * p[:, 2],
        k[0] * p[:, 1] - k[1] * p[:, 0]))
    kdp = p @ k
    rotated = p * c[:, None] + kxp * s[:, None] + np.outer(kdp * (1.0 - c), k)
    small = np.abs(theta) < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - c) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - s) / th**3)
    pxr = np.cross(phi, rho)
    ppxr = np.cross(phi, pxr)
    trans = (np.outer(f, rho) + np.outer(a * f**2, pxr) + np.outer(b * f**3, ppxr))
    return rotated + trans


def normalized_quat(quat_xyzw) -> np.ndarray:
    """Scalar-last quaternion (4,) float64 divided by its norm, or ValueError (zero / not finite).

    The same arithmetic as ``msgs.convert.quat_to_rotation`` before its ``Rotation``: a
    message's orientation checked and normalised without building a ``Rotation`` object
    (the rotation itself is made later, for many samples in one batch).
    """
    arr = np.array(quat_xyzw, dtype=float)
    norm = np.linalg.norm(arr)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError("quaternion is zero or not finite")
    return arr / norm


def rotations_of_unit_quats(unit_quats: np.ndarray) -> tuple[np.ndarray, Rotation]:
    """``(R (K, 3, 3), rotation)`` for unit quaternions (K, 4): the matrices
    ``Rotation.from_quat(q_k).as_matrix()`` and ``Rotation.from_matrix(R_k)`` of those
    matrices (whose ``as_quat`` differs from ``q_k`` in the last bits), all K in one batch.

    This is what ``msgs.convert.pose_to_matrix`` followed by ``Rotation.from_matrix`` of
    the 4x4 gives, with the same numbers per sample (scipy treats every row of a batch on
    its own). ``from_matrix`` skips its orthogonality test (``assume_valid=True``): a
    matrix scipy made from a unit quaternion is orthogonal to ~1e-15, far inside the
    test's 1e-12, so the test would pass and the result is the same; the test is most of
    that call's cost (~0.1 ms).
    """
    q = np.asarray(unit_quats, dtype=float).reshape(-1, 4)
    R = Rotation.from_quat(q).as_matrix()
    return R, Rotation.from_matrix(R, assume_valid=True)


def rotation_angle_deg(R: np.ndarray | Rotation) -> float:
    """Rotation angle of a rotation matrix / Rotation, in degrees."""
    rot = R if isinstance(R, Rotation) else Rotation.from_matrix(np.asarray(R)[:3, :3])
    return float(np.degrees(np.linalg.norm(rot.as_rotvec())))


@dataclass
class PoseTrajectory:
    """A time-sorted trajectory ``T_ref_body(t)`` with SO(3) slerp + linear interpolation.

    ``stamps_ns`` int64 (strictly increasing), ``rotations`` (Rotation of len N),
    ``translations`` (N, 3). ``interpolate`` is vectorised over query times and
    refuses to extrapolate (returns a validity mask), because a pose outside the
    known span is not a pose.

    The attitude between two samples is the exact slerp (shortest geodesic, as
    scipy ``Slerp``): ``q(t) = q_k * exp(w * log(q_k^-1 q_k+1))``, with the per-segment
    relative rotation vectors precomputed once, so that a query over a whole cloud
    is a handful of column operations instead of one ``Slerp`` evaluation per point.
    """

    stamps_ns: np.ndarray
    rotations: Rotation
    translations: np.ndarray

    def __post_init__(self) -> None:
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        self.translations = np.asarray(self.translations, dtype=float).reshape(-1, 3)
        n = len(self.stamps_ns)
        if self.rotations.single:
            self.rotations = Rotation.from_quat(self.rotations.as_quat()[None, :])
        if n == 0 or len(self.rotations) != n or len(self.translations) != n:
            raise ValueError("PoseTrajectory needs equal, non-zero numbers of stamps/poses")
        dt_ns = np.diff(self.stamps_ns)
        if n > 1 and np.any(dt_ns <= 0):
            raise ValueError("PoseTrajectory stamps must be strictly increasing")
        self._t0 = int(self.stamps_ns[0])
        self._quats = self.rotations.as_quat()
        if n > 1:
            delta = self.rotations[:-1].inv() * self.rotations[1:]
            self._seg_rotvec = delta.as_rotvec()
            self._seg_dt_ns = dt_ns.astype(float)
        else:
            self._seg_rotvec = np.zeros((0, 3))
            self._seg_dt_ns = np.zeros(0)
        self._seg_angle = np.linalg.norm(self._seg_rotvec, axis=1)
        self._seg_axis = self._seg_rotvec / np.where(self._seg_angle > 0, self._seg_angle,
                                                     1.0)[:, None]
        self._chain_key: tuple[bytes, bytes] | None = None   # chain_T's per-segment cache

    @classmethod
    def from_matrices(cls, stamps_ns: np.ndarray, T_ref_body: np.ndarray) -> PoseTrajectory:
        """Trajectory from stamps and a stack of 4x4 poses ``T_ref_body``."""
        T = np.asarray(T_ref_body, dtype=float).reshape(-1, 4, 4)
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
        """Mask of query times inside ``[start_ns, end_ns]``."""
        q = np.asarray(query_ns, dtype=np.int64)
        return (q >= self.stamps_ns[0]) & (q <= self.stamps_ns[-1])

    def interpolate_quat(self, query_ns: np.ndarray,
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses at ``query_ns`` as ``(quats (N, 4) xyzw, translations (N, 3), valid (N,))``.

        The fast form of :meth:`interpolate` (no ``Rotation`` object is built).
        Queries outside the span are clamped to the end poses and flagged invalid.
        """
        q = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
        valid = self.covers(q)
        n = len(self.stamps_ns)
        if n == 1:
            m = len(q)
            return (np.tile(self._quats[0], (m, 1)), np.tile(self.translations[0], (m, 1)),
                    valid)
        qc = np.minimum(np.maximum(q, self.stamps_ns[0]), self.stamps_ns[-1])  # (np.clip)
        idx = np.searchsorted(self.stamps_ns, qc, side="right") - 1
        np.minimum(np.maximum(idx, 0, out=idx), n - 2, out=idx)
        w = (qc - self.stamps_ns[idx]).astype(float)
        w /= self._seg_dt_ns[idx]
        # q = q_k * exp(w * phi_k): exact slerp, on columns (no (N, 4) temporaries)
        ang = self._seg_angle[idx] * w
        half = 0.5 * ang
        s = np.sin(half)
        axis = self._seg_axis[idx]
        dx, dy, dz = axis[:, 0] * s, axis[:, 1] * s, axis[:, 2] * s
        dw = np.cos(half)
        q0 = self._quats[idx]
        x1, y1, z1, w1 = q0[:, 0], q0[:, 1], q0[:, 2], q0[:, 3]
        quat = np.empty((len(q), 4))
        quat[:, 0] = w1 * dx + x1 * dw + y1 * dz - z1 * dy
        quat[:, 1] = w1 * dy - x1 * dz + y1 * dw + z1 * dx
        quat[:, 2] = w1 * dz + x1 * dy - y1 * dx + z1 * dw
        quat[:, 3] = w1 * dw - x1 * dx - y1 * dy - z1 * dz
        t0 = self.translations[idx]
        trans = t0 + (self.translations[idx + 1] - t0) * w[:, None]
        return quat, trans, valid

    def chain_T(self, query_ns: np.ndarray, T_left: np.ndarray | None = None,
                T_right: np.ndarray | None = None) -> np.ndarray:
        """``T_left @ T_ref_body(t) @ T_right`` at ``query_ns`` as (N, 3, 4) float64.

        The same exact slerp + linear interpolation as :meth:`interpolate_quat`
        (queries clamped to the span), with the constant factors folded into the
        per-segment quaternions once: per query this is one ``cos``/``sin``, a linear
        combination of two quaternions, the quaternion -> matrix formula and the
        translation, all on columns. ``motion.relative_sweep_poses`` evaluates the
        deskew poses on its time grid with it.

        With ``q(t) = q_k * exp(w phi_k)`` and ``exp(w phi_k) = (sin(w a_k / 2) u_k,
        cos(w a_k / 2))``: ``q_L q(t) q_R = cos(.) (q_L q_k q_R) + sin(.) (q_L q_k u_k q_R)``.
        The translation is ``R_full R_R^T t_R + L_R (t_k + w (t_k+1 - t_k)) + t_L``.
        """
        m = len(np.atleast_1d(query_ns))
        return np.ascontiguousarray(self.chain_cols(query_ns, T_left, T_right).T).reshape(m, 3, 4)

    def chain_cols(self, query_ns: np.ndarray, T_left: np.ndarray | None = None,
                   T_right: np.ndarray | None = None) -> np.ndarray:
        """:meth:`chain_T` component-major: (12, N) float64, row ``4 i + j`` = element (i, j)."""
        L = np.eye(4) if T_left is None else np.asarray(T_left, dtype=float)
        Rr = np.eye(4) if T_right is None else np.asarray(T_right, dtype=float)
        q = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
        m = len(q)
        n = len(self.stamps_ns)
        if n == 1 or m == 0:
            T = L @ make_T(Rotation.from_quat(self._quats[0]), self.translations[0]) @ Rr
            return np.repeat(T[:3, :4].reshape(12, 1), m, axis=1)
        key = (L.tobytes(), Rr.tobytes())
        if self._chain_key != key:
            LR = L[:3, :3]
            q_L = _quat_of_matrix(LR)
            q_R = _quat_of_matrix(Rr[:3, :3])
            qa = _quat_mul_cols(q_L[None, :], self._quats[:-1])
            u = np.zeros((n - 1, 4))
            u[:, :3] = self._seg_axis
            A = _quat_mul_cols(qa, q_R)
            B = _quat_mul_cols(_quat_mul_cols(qa, u), q_R)
            t0 = self.translations[:-1] @ LR.T + L[:3, 3]
            dt = (self.translations[1:] - self.translations[:-1]) @ LR.T
            # per segment (component-major): A (4), B (4), t0 (3), dt (3), half angle (1)
            self._chain_seg = np.ascontiguousarray(
                np.column_stack((A, B, t0, dt, 0.5 * self._seg_angle)).T)
            self._chain_u = Rr[:3, :3].T @ Rr[:3, 3]
            self._chain_key = key
        qc = np.minimum(np.maximum(q, self.stamps_ns[0]), self.stamps_ns[-1])  # (np.clip)
        idx = np.searchsorted(self.stamps_ns, qc, side="right") - 1
        np.minimum(np.maximum(idx, 0, out=idx), n - 2, out=idx)
        if m > 1 and np.all(idx[1:] >= idx[:-1]):     # sorted queries: runs per segment
            seg = np.repeat(self._chain_seg, np.bincount(idx, minlength=n - 1), axis=1)
        else:
            seg = np.take(self._chain_seg, idx, axis=1)
        # one workspace for every temporary (see _quat_to_matrix_rows)
        work = np.empty((16, m))
        w, half, c, s, qx, qy, qz = work[9:16]
        np.subtract(qc, self.stamps_ns[idx], out=w, casting="unsafe")
        w /= self._seg_dt_ns[idx]
        np.multiply(seg[14], w, out=half)
        np.cos(half, out=c)
        np.sin(half, out=s)
        out = np.empty((12, m))
        qw = out[3]                                    # free until the translation
        for qi, k in ((qx, 0), (qy, 1), (qz, 2), (qw, 3)):
            np.multiply(c, seg[k], out=qi)
            np.multiply(s, seg[4 + k], out=half)
            qi += half
        _quat_to_matrix_rows(qx, qy, qz, qw, out, work)
        u = self._chain_u
        for i in range(3):
            r = 4 * i
            t = out[r + 3]
            np.multiply(w, seg[11 + i], out=t)
            t += seg[8 + i]
            for j in range(3):
                if u[j]:
                    np.multiply(out[r + j], u[j], out=half)
                    t += half
        return out

    def interpolate(self, query_ns: np.ndarray) -> tuple[Rotation, np.ndarray, np.ndarray]:
        """Poses at ``query_ns``: ``(rotations, translations (N, 3), valid (N,) bool)``.

        Queries outside the span are clamped to the end poses and flagged invalid.
        """
        quat, trans, valid = self.interpolate_quat(query_ns)
        return Rotation.from_quat(quat), trans, valid

    def interpolate_T(self, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_ref_body (N, 4, 4), valid)`` at the query times."""
        rot, trans, valid = self.interpolate(query_ns)
        return make_T(rot, trans), valid

    def pose_T(self, stamp_ns: int) -> np.ndarray:
        """Single 4x4 pose (clamped to the span): ``interpolate_T`` at one stamp."""
        quat, trans, _ = self.interpolate_quat(np.array([stamp_ns]))
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(quat[0]).as_matrix()
        T[:3, 3] = trans[0]
        return T

    def transform_points(self, query_ns: np.ndarray, points_body: np.ndarray,
                         T_body_sensor: np.ndarray | None = None,
                         ) -> tuple[np.ndarray, np.ndarray]:
        """``p_ref = T_ref_body(t_i) @ T_body_sensor @ p_sensor`` per point, vectorised.

        Returns ``(points_ref (N, 3), valid (N,))``.
        """
        pts = np.asarray(points_body, dtype=float)
        if T_body_sensor is not None:
            pts = apply_T(T_body_sensor, pts)
        quat, trans, valid = self.interpolate_quat(query_ns)
        return quat_apply(quat, pts) + trans, valid
