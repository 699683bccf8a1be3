"""Weighted closed-form similarity against known transforms and an iterative solution."""

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from lidar_registration.similarity import (
    ConjugateFeatures,
    SimilarityError,
    apply_similarity,
    estimate_similarity,
)


def _truth(rng, scale=1.37):
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t = rng.uniform(-50, 50, 3)
    return scale, R, t


def _mixed(rng, s, R, t, n_pts=12, n_vec=8, n_planes=6, n_lines=5, noise=0.0):
    p_src = rng.uniform(-20, 20, (n_pts, 3))
    p_tgt = s * p_src @ R.T + t + rng.normal(scale=noise, size=p_src.shape)
    v_src = rng.normal(size=(n_vec, 3))
    v_src /= np.linalg.norm(v_src, axis=1, keepdims=True)
    v_tgt = v_src @ R.T + rng.normal(scale=noise * 0.01, size=v_src.shape)
    n_src = rng.normal(size=(n_planes, 3))
    n_src /= np.linalg.norm(n_src, axis=1, keepdims=True)
    d_src = rng.uniform(-10, 10, n_planes)
    n_tgt = n_src @ R.T
    d_tgt = s * d_src + n_tgt @ t + rng.normal(scale=noise, size=n_planes)
    n_tgt = n_tgt + rng.normal(scale=noise * 0.01, size=n_tgt.shape)
    l_pt = rng.uniform(-10, 10, (n_lines, 3))
    l_dir = rng.normal(size=(n_lines, 3))
    l_dir /= np.linalg.norm(l_dir, axis=1, keepdims=True)
    # the target line point is a different point on the same line
    shift = rng.uniform(-5, 5, (n_lines, 1))
    l_pt_tgt = s * (l_pt + shift * l_dir) @ R.T + t
    return ConjugateFeatures(
        points_source=p_src, points_target=p_tgt,
        vectors_source=v_src, vectors_target=v_tgt,
        planes_source=np.c_[n_src, d_src], planes_target=np.c_[n_tgt, d_tgt],
        lines_source=np.c_[l_pt, l_dir], lines_target=np.c_[l_pt_tgt, l_dir @ R.T],
    )


def test_noise_free_mixed_features_exact():
    rng = np.random.default_rng(1)
    s, R, t = _truth(rng)
    res = estimate_similarity(_mixed(rng, s, R, t))
    assert abs(res.scale - s) < 1e-9
    assert np.abs(res.R - R).max() < 1e-9
    assert np.abs(res.t - t).max() < 1e-9
    assert np.isclose(np.linalg.det(res.R), 1.0)


def test_fix_scale_rigid():
    rng = np.random.default_rng(2)
    _, R, t = _truth(rng)
    f = _mixed(rng, 1.0, R, t)
    res = estimate_similarity(f, fix_scale=True)
    assert res.scale == 1.0
    assert np.abs(res.T_target_source[:3, 3] - t).max() < 1e-9


def test_planes_and_lines_only_no_points_rigid():
    """Rotation from normals and line directions, translation from offsets and line points."""
    rng = np.random.default_rng(3)
    _, R, t = _truth(rng)
    f = _mixed(rng, 1.0, R, t, n_pts=0)
    res = estimate_similarity(f, fix_scale=True)
    assert np.abs(res.R - R).max() < 1e-9
    assert np.abs(res.t - t).max() < 1e-9


def test_reflection_is_never_returned():
    """Coplanar vectors admit a reflection; the det fix must return a proper rotation."""
    rng = np.random.default_rng(4)
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    v = np.c_[rng.normal(size=(6, 2)), np.zeros(6)]
    f = ConjugateFeatures(vectors_source=v, vectors_target=v @ R.T,
                          points_source=np.eye(3), points_target=np.eye(3) @ R.T)
    res = estimate_similarity(f, fix_scale=True)
    assert np.isclose(np.linalg.det(res.R), 1.0)
    assert np.abs(res.R - R).max() < 1e-9


def _iterative_wls(f: ConjugateFeatures, x0):
    """Joint weighted least squares over (rotvec, t, log s), scipy.optimize."""
    def resid(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        t, s = x[3:6], np.exp(x[6])
        r = []
        sw = np.sqrt(f.point_weights)[:, None]
        r.append((sw * (f.points_target - s * f.points_source @ R.T - t)).ravel())
        sw = np.sqrt(f.vector_weights)[:, None]
        r.append((sw * (f.vectors_target - f.vectors_source @ R.T)).ravel())
        n = f.planes_source[:, :3] @ R.T
        sw = np.sqrt(f.plane_normal_weights)[:, None]
        r.append((sw * (f.planes_target[:, :3] - n)).ravel())
        r.append(np.sqrt(f.plane_offset_weights)
                 * (f.planes_target[:, 3] - s * f.planes_source[:, 3] - n @ t))
        return np.concatenate(r)
    sol = least_squares(resid, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return Rotation.from_rotvec(sol.x[:3]).as_matrix(), sol.x[3:6], np.exp(sol.x[6])


def test_agrees_with_iterative_wls_on_noisy_features():
    rng = np.random.default_rng(5)
    s, R, t = _truth(rng, scale=1.05)
    f = _mixed(rng, s, R, t, n_pts=40, n_vec=20, n_planes=10, n_lines=0, noise=0.02)
    f = ConjugateFeatures(
        points_source=f.points_source, points_target=f.points_target,
        point_weights=np.full(40, 1 / 0.02**2),
        vectors_source=f.vectors_source, vectors_target=f.vectors_target,
        vector_weights=np.full(20, 1 / 0.0002**2),
        planes_source=f.planes_source, planes_target=f.planes_target,
        plane_normal_weights=np.full(10, 1 / 0.0002**2),
        plane_offset_weights=np.full(10, 1 / 0.02**2),
    )
    res = estimate_similarity(f)
    x0 = np.r_[Rotation.from_matrix(R).as_rotvec() + 0.05, t + 1.0, np.log(s) + 0.02]
    R_ls, t_ls, s_ls = _iterative_wls(f, x0)
    # both are off the truth by the noise ...
    err_cf = np.rad2deg(Rotation.from_matrix(res.R @ R.T).magnitude())
    assert err_cf > 1e-6
    # ... and agree with each other far better than the noise level
    d_rot = np.rad2deg(Rotation.from_matrix(res.R @ R_ls.T).magnitude())
    assert d_rot < 2e-3
    assert abs(res.scale - s_ls) < 2e-4
    assert np.linalg.norm(res.t - t_ls) < 5e-3


def test_down_weighted_outlier_barely_moves_solution():
    rng = np.random.default_rng(6)
    _, R, t = _truth(rng)
    f = _mixed(rng, 1.0, R, t, n_pts=20, n_vec=10, n_planes=0, n_lines=0, noise=0.0)
    clean = estimate_similarity(f, fix_scale=True)
    bad_tgt = f.points_target.copy()
    bad_tgt[0] += [3.0, -2.0, 4.0]  # a gross outlier
    bad_vec = f.vectors_target.copy()
    bad_vec[0] = np.roll(bad_vec[0], 1)
    kw = dict(points_source=f.points_source, points_target=bad_tgt,
              vectors_source=f.vectors_source, vectors_target=bad_vec)
    equal = estimate_similarity(ConjugateFeatures(**kw), fix_scale=True)
    w_p = np.ones(20)
    w_p[0] = 1e-6
    w_v = np.ones(10)
    w_v[0] = 1e-6
    down = estimate_similarity(
        ConjugateFeatures(**kw, point_weights=w_p, vector_weights=w_v), fix_scale=True)
    move_equal = np.linalg.norm(equal.t - clean.t)
    move_down = np.linalg.norm(down.t - clean.t)
    assert move_equal > 0.05
    assert move_down < 1e-4 * move_equal / 0.05
    ang = Rotation.from_matrix(down.R @ clean.R.T).magnitude()
    assert ang < 1e-5


def test_degenerate_features_rejected_with_reason():
    f = ConjugateFeatures(planes_source=[[0, 0, 1, 1]], planes_target=[[0, 0, 1, 2]])
    with pytest.raises(SimilarityError) as err:
        estimate_similarity(f, fix_scale=True)
    assert err.value.reason == "rotation_degenerate"
    # parallel planes only: rotation ok from two directions, translation rank-deficient
    f = ConjugateFeatures(
        planes_source=[[0, 0, 1, 1], [1, 0, 0, 2]], planes_target=[[0, 0, 1, 2], [1, 0, 0, 2]])
    with pytest.raises(SimilarityError) as err:
        estimate_similarity(f, fix_scale=True)
    assert err.value.reason == "translation_degenerate"
    with pytest.raises(SimilarityError):
        ConjugateFeatures(points_source=np.zeros((2, 3)), points_target=np.zeros((3, 3)))


def test_apply_similarity_roundtrip():
    rng = np.random.default_rng(7)
    s, R, t = _truth(rng)
    f = _mixed(rng, s, R, t)
    T = estimate_similarity(f).T_target_source
    assert np.allclose(apply_similarity(T, f.points_source), f.points_target, atol=1e-8)
