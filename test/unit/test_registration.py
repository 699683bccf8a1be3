"""Registration: ICP recovers known transforms, degeneracy is detected, coarse registration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration.mapping_synthetic import (
    cast_scan,
    corridor_scene,
    mesh_to_scene,
    street_scene,
)
from lidar_registration.registration import (
    RegistrationConfig,
    RegistrationTarget,
    coarse_register,
    degeneracy,
    downsample,
    icp,
    point_to_plane_hessian,
    remove_ground_zvar,
)
from lidar_registration.se3 import invert_T, make_T, rotation_angle_deg


@pytest.fixture(scope="module")
def street():
    return mesh_to_scene(street_scene(length_m=200.0, seed=4))


def _errors(T_est, T_true):
    D = invert_T(T_true) @ T_est
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])


def _pose(x, y=0.0, yaw_deg=0.0, z=1.8):
    return make_T(Rotation.from_euler("z", yaw_deg, degrees=True), [x, y, z])


def test_icp_recovers_known_transform(street):
    rng = np.random.default_rng(0)
    T_map_a = _pose(60.0)
    T_map_b = _pose(61.2, 0.3, 2.0)
    scan_a = cast_scan(street, T_map_a, rng=rng)
    scan_b = cast_scan(street, T_map_b, rng=rng)
    target = RegistrationTarget(downsample(scan_a, 0.3))
    T_a_b = invert_T(T_map_a) @ T_map_b  # truth: b -> a
    # initial guess off by 0.4 m / 1.5 deg
    T_init = T_a_b @ make_T(Rotation.from_euler("z", 1.5, degrees=True), [0.3, -0.25, 0.05])
    res = icp(scan_b, target, T_init)
    dt, dr = _errors(res.T, T_a_b)
    assert res.converged and res.fitness > 0.6
    assert dt < 0.05 and dr < 0.2
    e0 = _errors(T_init, T_a_b)
    assert dt < e0[0] / 5
    assert not res.degeneracy.degenerate


def test_icp_gicp_variant_recovers_transform(street):
    rng = np.random.default_rng(1)
    cfg = RegistrationConfig(method="gicp", max_iterations=60)
    T_map_a, T_map_b = _pose(80.0), _pose(80.8, -0.2, -1.0)
    target = RegistrationTarget(downsample(cast_scan(street, T_map_a, rng=rng), 0.3), cfg)
    T_a_b = invert_T(T_map_a) @ T_map_b
    res = icp(cast_scan(street, T_map_b, rng=rng), target,
              T_a_b @ make_T(Rotation.identity(), [0.3, 0.2, 0.0]), cfg)
    dt, dr = _errors(res.T, T_a_b)
    assert dt < 0.05 and dr < 0.2


def test_degenerate_corridor_is_detected():
    rng = np.random.default_rng(2)
    scene = mesh_to_scene(corridor_scene())
    T_a, T_b = _pose(100.0, z=1.5), _pose(101.0, z=1.5)
    target = RegistrationTarget(downsample(cast_scan(scene, T_a, rng=rng), 0.3))
    res = icp(cast_scan(scene, T_b, rng=rng), target, invert_T(T_a) @ T_b)
    deg = res.degeneracy
    assert deg.degenerate
    # the unconstrained direction is translation along the corridor axis (x)
    d = np.array(deg.directions[0])
    assert abs(d[3]) > 0.9
    assert deg.min_eig_translation < 0.03
    # the constrained information has nothing left along the axis
    Hc = deg.constrained_hessian
    assert abs(Hc[3, 3]) < 1e-6 * np.abs(Hc).max()
    # whereas the street is well constrained
    street = mesh_to_scene(street_scene(length_m=200.0, seed=4))
    tgt2 = RegistrationTarget(downsample(cast_scan(street, T_a, rng=rng), 0.3))
    res2 = icp(cast_scan(street, T_b, rng=rng), tgt2, invert_T(T_a) @ T_b)
    assert not res2.degeneracy.degenerate
    assert res2.degeneracy.min_eig_translation > 3 * deg.min_eig_translation


def test_hessian_of_three_planes_is_full_rank_and_two_planes_is_not():
    rng = np.random.default_rng(3)
    n = 300
    pts = rng.uniform(-10, 10, (n, 3))
    normals = np.repeat(np.eye(3), n // 3, axis=0)
    H = point_to_plane_hessian(pts, normals)
    assert not degeneracy(H, n).degenerate
    H2 = point_to_plane_hessian(pts[: 2 * n // 3], normals[: 2 * n // 3])
    deg2 = degeneracy(H2, 2 * n // 3)
    assert deg2.degenerate and deg2.min_eig_translation < 1e-9


def test_coarse_registration_recovers_90deg_5m(street):
    rng = np.random.default_rng(5)
    T_map_a = _pose(100.0)
    T_map_b = _pose(105.0, 0.0, 90.0)  # 5 m along, 90 degrees yaw, no prior given
    scan_a = cast_scan(street, T_map_a, rng=rng)
    scan_b = cast_scan(street, T_map_b, rng=rng)
    res = coarse_register(scan_b, scan_a)
    dt, dr = _errors(res.T, invert_T(T_map_a) @ T_map_b)
    assert dt < 0.1 and dr < 0.5, (dt, dr)


def test_ground_removal_keeps_structure():
    rng = np.random.default_rng(6)
    ground = np.c_[rng.uniform(0, 20, (2000, 2)), rng.normal(0, 0.01, 2000)]
    wall = np.c_[np.full(500, 5.0), rng.uniform(0, 20, 500), rng.uniform(0, 4, 500)]
    kept = remove_ground_zvar(np.r_[ground, wall], 1.0, 0.01)
    assert len(kept) >= 450 and (np.abs(kept[:, 0] - 5.0) < 1.0).mean() > 0.9


def test_too_few_points_is_reported_not_raised():
    target = RegistrationTarget(np.zeros((5, 3)))
    res = icp(np.random.default_rng(0).normal(size=(10, 3)), target, np.eye(4))
    assert not res.converged and res.n_inliers == 0


def test_icp_reports_q_a_q_r_that_separate_good_from_bad_alignment(street):
    """q_a / q_r of the converged registration are at the noise level; the same
    correspondences scored at a wrong transform (no iterations) are clearly worse."""
    rng = np.random.default_rng(1)
    T_map_a = _pose(80.0)
    T_map_b = _pose(81.0, 0.2, 1.0)
    scan_a = cast_scan(street, T_map_a, rng=rng)
    scan_b = cast_scan(street, T_map_b, rng=rng)
    target = RegistrationTarget(downsample(scan_a, 0.3))
    T_a_b = invert_T(T_map_a) @ T_map_b
    good = icp(scan_b, target, T_a_b)
    assert good.converged and np.isfinite(good.q_a_m) and np.isfinite(good.q_r_rad)
    assert good.q_a_m < 0.06 and good.q_r_rad < 0.25
    assert good.quality_regime
    cfg = RegistrationConfig(max_iterations=1)
    T_bad = T_a_b @ make_T(Rotation.from_euler("z", 3.0, degrees=True), [0.25, 0.0, 0.0])
    bad = icp(scan_b, target, T_bad, cfg)
    assert bad.q_a_m > 1.5 * good.q_a_m
    off = RegistrationConfig(quality_indexes=False)
    assert np.isnan(icp(scan_b, target, T_a_b, off).q_a_m)
    # the per-call override (the mapper computes them on every few scans only)
    assert np.isnan(icp(scan_b, target, T_a_b, quality=False).q_a_m)
    assert np.isfinite(icp(scan_b, target, T_a_b, off, quality=True).q_a_m)


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "gm", "l2"])
def test_icp_other_kernels_recover_the_transform(street, kernel):
    rng = np.random.default_rng(1)
    T_map_a, T_map_b = _pose(40.0), _pose(40.8, -0.2, 1.0)
    target = RegistrationTarget(downsample(cast_scan(street, T_map_a, rng=rng), 0.3))
    T_a_b = invert_T(T_map_a) @ T_map_b
    T_init = T_a_b @ make_T(Rotation.from_euler("z", 0.5, degrees=True), [0.1, 0.1, 0.0])
    res = icp(cast_scan(street, T_map_b, rng=rng), target, T_init,
              RegistrationConfig(kernel=kernel, kernel_scale_m=0.3))
    dt, dr = _errors(res.T, T_a_b)
    assert res.converged and dt < 0.05 and dr < 0.2, (kernel, dt, dr)
