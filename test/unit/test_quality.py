"""q_a / q_r against brute-force computations, and the four regimes."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration.quality import (
    QualityThresholds,
    angles_between,
    interpret,
    plane_projection_residuals,
    registration_quality,
)
from lidar_registration.similarity import ConjugateFeatures


def _brute_angle(a, b):
    a = [float(x) for x in a]
    b = [float(x) for x in b]
    dot = sum(x * y for x, y in zip(a, b))
    na = math.sqrt(sum(x * x for x in a))
    nb = math.sqrt(sum(x * x for x in b))
    return math.acos(max(-1.0, min(1.0, dot / (na * nb))))


def _brute_projection(p, plane):
    n = [float(x) for x in plane[:3]]
    norm = math.sqrt(sum(x * x for x in n))
    n = [x / norm for x in n]
    d = float(plane[3]) / norm
    dist = sum(pi * ni for pi, ni in zip(p, n)) - d
    return [pi - dist * ni for pi, ni in zip(p, n)]


def test_q_a_q_r_equal_brute_force():
    rng = np.random.default_rng(11)
    R = Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix()
    t = np.array([3.0, -1.0, 2.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    p_src = rng.uniform(-5, 5, (7, 3))
    p_tgt = p_src @ R.T + t + rng.normal(scale=0.05, size=(7, 3))
    v_src = rng.normal(size=(5, 3))
    v_tgt = v_src @ R.T + rng.normal(scale=0.02, size=(5, 3))
    n_src = np.array([[0, 0, 1.0], [1, 0, 0]])
    planes_src = np.c_[n_src, [0.5, 2.0]]
    n_tgt = n_src @ R.T + rng.normal(scale=0.01, size=(2, 3))
    planes_tgt = np.c_[n_tgt, n_src @ R.T @ t + [0.5, 2.0] + [0.03, -0.04]]
    plane_pts = [rng.uniform(-3, 3, (4, 3)), rng.uniform(-3, 3, (3, 3))]
    for k, pts in enumerate(plane_pts):  # put them on their source planes
        n, d = planes_src[k, :3], planes_src[k, 3]
        pts -= ((pts @ n) - d)[:, None] * n
    f = ConjugateFeatures(points_source=p_src, points_target=p_tgt,
                          vectors_source=v_src, vectors_target=v_tgt,
                          planes_source=planes_src, planes_target=planes_tgt)
    q = registration_quality(f, T, plane_points_source=plane_pts)

    # brute force, plain Python
    sq, n = 0.0, 0
    for i in range(7):
        x = [sum(T[r][c] * p_src[i][c] for c in range(3)) + T[r][3] for r in range(3)]
        sq += sum((p_tgt[i][r] - x[r]) ** 2 for r in range(3))
        n += 1
    for k in range(2):
        n_reg = [sum(R[r][c] * planes_src[k][c] for c in range(3)) for r in range(3)]
        d_reg = planes_src[k][3] + sum(n_reg[r] * t[r] for r in range(3))
        for p in plane_pts[k]:
            x = [sum(T[r][c] * p[c] for c in range(3)) + T[r][3] for r in range(3)]
            a = _brute_projection(x, n_reg + [d_reg])
            b = _brute_projection(x, list(planes_tgt[k]))
            sq += sum((a[r] - b[r]) ** 2 for r in range(3))
            n += 1
    qa = math.sqrt(sq / n)
    angles = []
    for vs, vt in list(zip(v_src, v_tgt)) + list(zip(planes_src[:, :3], planes_tgt[:, :3])):
        angles.append(_brute_angle([sum(R[r][c] * vs[c] for c in range(3)) for r in range(3)],
                                   vt))
    qr = math.sqrt(sum(a * a for a in angles) / len(angles))
    assert q.n == n and q.m == len(angles)
    assert abs(q.q_a - qa) < 1e-12
    assert abs(q.q_r - qr) < 1e-12


def test_angles_small_and_axial():
    a = np.array([[1.0, 0, 0]])
    b = np.array([[1.0, 1e-9, 0]])
    assert abs(angles_between(a, b)[0] - 1e-9) < 1e-18  # arccos would return 0 here
    assert abs(angles_between(a, -a, axial=True)[0]) < 1e-15
    assert abs(angles_between(a, -a)[0] - np.pi) < 1e-15


def test_projection_residual_parallel_planes_is_offset():
    v = plane_projection_residuals(np.array([[1.0, 2, 3]]), [0, 0, 1, 0], [0, 0, -1, -0.2])
    assert np.allclose(v, [[0, 0, 0.2]])


def test_four_regimes():
    th = QualityThresholds(q_a_poor_m=0.1, q_r_good_rad=1e-3)
    assert interpret(0.03, 1e-4, th)["regime"] == "consistent"
    assert interpret(0.03, 1e-2, th)["regime"] == "both_moderate"
    assert interpret(0.5, 1e-4, th)["regime"] == "poor_position"
    assert interpret(0.5, 1e-2, th)["regime"] == "both_poor"
    assert interpret(float("nan"), 1e-4, th)["regime"] == "poor_position"


def test_registration_with_wrong_rotation_shows_in_q_r_not_only_q_a():
    """Points on a small patch hide a rotation in q_a; the normals reveal it in q_r."""
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.05, 0.05, (20, 3))
    R_err = Rotation.from_rotvec([0, 0, np.deg2rad(2.0)]).as_matrix()
    n = np.array([[1.0, 0, 0], [0, 1, 0]])
    f = ConjugateFeatures(points_source=p, points_target=p @ R_err.T,
                          vectors_source=n, vectors_target=n @ R_err.T)
    q = registration_quality(f, np.eye(4))
    assert q.q_a < 0.01
    assert abs(q.q_r - np.deg2rad(2.0)) < 1e-9
    assert q.regime == "both_moderate"


def test_scan_to_map_quality_equals_brute_force():
    import math

    from lidar_registration.quality import scan_to_map_quality

    rng = np.random.default_rng(5)
    n = 200
    q = rng.uniform(-10, 10, (n, 3))
    nt = rng.normal(size=(n, 3))
    nt /= np.linalg.norm(nt, axis=1, keepdims=True)
    offsets = rng.normal(0, 0.02, n)
    offsets[:5] = 1.0  # outliers beyond 0.3 m: not conjugate
    p = q + offsets[:, None] * nt + np.cross(nt, rng.normal(size=(n, 3))) * 0.1
    tilt = rng.normal(0, 0.01, (n, 3))
    ns = nt + tilt
    ns /= np.linalg.norm(ns, axis=1, keepdims=True)
    ns[::2] *= -1  # normal signs are arbitrary
    res = scan_to_map_quality(p, ns, q, nt, inlier_m=0.3)
    sq, ang, count = 0.0, 0.0, 0
    for i in range(n):
        d = sum((p[i][k] - q[i][k]) * nt[i][k] for k in range(3))
        if abs(d) > 0.3:
            continue
        count += 1
        sq += d * d
        c = abs(sum(ns[i][k] * nt[i][k] for k in range(3)))
        ang += math.acos(min(c, 1.0)) ** 2
    assert res.n == res.m == count == n - 5
    assert res.q_a == pytest.approx(math.sqrt(sq / count), rel=1e-9)
    assert res.q_r == pytest.approx(math.sqrt(ang / count), rel=1e-6)
    assert 0.015 < res.q_a < 0.025 and res.q_r < 0.03
