"""Map metrics: cloud-to-mesh, rigid alignment, completeness, drift, on known geometry."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration.evaluation.mapping import (
    align_to_mesh,
    cloud_to_mesh,
    completeness,
    drift_percent,
    mesh_scene,
)
from lidar_registration.mapping_synthetic import cast_scan, street_scene
from lidar_registration.se3 import make_T, rotation_angle_deg


def test_alignment_recovers_a_rigid_offset_and_relative_error_is_noise():
    mesh = street_scene(length_m=120.0, seed=3)
    scene = mesh_scene(mesh)
    rng = np.random.default_rng(0)
    # points on the surfaces: noise-free scans from three places along the street
    pts = np.concatenate([cast_scan(scene, make_T(Rotation.identity(), [x, 0.0, 1.8]),
                                    range_noise_m=0.0) + [x, 0.0, 1.8]
                          for x in (20.0, 50.0, 80.0)])
    pts = pts + rng.normal(0, 0.01, pts.shape)
    T_off = make_T(Rotation.from_euler("z", 0.3, degrees=True), [0.4, -0.3, 0.1])
    moved = pts @ T_off[:3, :3].T + T_off[:3, 3]
    d_abs = cloud_to_mesh(moved, scene)
    assert np.sqrt(np.mean(d_abs**2)) > 0.1
    T = align_to_mesh(moved, scene)
    back = T @ T_off
    assert np.linalg.norm(back[:3, 3]) < 0.03 and rotation_angle_deg(back[:3, :3]) < 0.05
    d_rel = cloud_to_mesh(moved @ T[:3, :3].T + T[:3, 3], scene)
    assert np.sqrt(np.mean(d_rel**2)) < 0.02


def test_completeness_counts_covered_truth_points():
    truth = np.c_[np.arange(100) * 0.5, np.zeros(100), np.zeros(100)]
    assert completeness(truth[:30] + [0.05, 0, 0], truth) == 0.3
    assert completeness(np.zeros((0, 3)), truth) == 0.0


def test_drift_percent_of_a_scaled_trajectory_is_the_scale_error():
    n = 400
    T_true = np.stack([make_T(Rotation.from_euler("z", 0.002 * i), [i * 1.0, 0.0, 0.0])
                       for i in range(n)])
    T_est = T_true.copy()
    T_est[:, :3, 3] *= 1.01  # 1 % too long
    dp, per = drift_percent(T_est, T_true)
    assert abs(dp - 1.0) < 0.05
    assert set(per) >= {"50m", "100m", "200m"}
    dp0, _ = drift_percent(T_true, T_true)
    assert dp0 < 1e-9
