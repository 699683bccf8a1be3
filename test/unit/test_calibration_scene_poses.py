"""Scene pose errors as random effects (``calibrate(scene_poses=True)``) and the combination of
independent calibration sessions (``combine_sessions``, ``calibrate --combine``).

Synthetic, built in the test: the four static scenes and plates of test_calibration.py,
observed with the TRUE mounting from the TRUE trajectory; the adjustment is given a
trajectory whose pose at each scene is off by a known position / attitude error (what a fused
trajectory has).
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from test_calibration import NOMINAL, T0, TRUE, _plates, _scenes

from lidar_registration.calibration import calibrate, combine_sessions
from lidar_registration.cli import main as cli_main
from lidar_registration.se3 import PoseTrajectory

SIGMA = [0.02, 0.02, 0.03, 0.01, 0.01, 0.01]     # per scene: m, m, m, deg, deg, deg


def _perturbed(traj: PoseTrajectory, dp: np.ndarray, dth_deg: np.ndarray) -> PoseTrajectory:
    """``traj`` with scene i's (stamps in [10 i, 10 i + 10) s) pose moved by ``dp[i]`` (map
    frame, m) and turned by ``Exp(dth[i]) R`` (map frame, deg)."""
    scene = ((traj.stamps_ns - T0) // 10_000_000_000).astype(int)
    rot = Rotation.from_rotvec(np.radians(dth_deg[scene])) * traj.rotations
    return PoseTrajectory(traj.stamps_ns, rot, traj.translations + dp[scene])


def _body_attitude_error_deg(traj, est):
    """Mean over the scenes of the body-frame attitude error (what passes 1:1 into the
    boresight: R_bore_est ~ Exp(-delta_body) R_bore_true)."""
    t = T0 + np.array([int((i * 10.0 + 1.013) * 1e9) for i in range(4)])
    r_true, _, _ = traj.interpolate(t)
    r_est, _, _ = est.interpolate(t)
    return np.degrees((r_true.inv() * r_est).as_rotvec()).mean(axis=0)


def test_scene_positions_do_not_leak_into_the_boresight():
    """Position errors that differ between scenes (1-2 cm, as the fused RTK trajectory's)
    cannot be absorbed by one lever arm; the fixed-trajectory adjustment then turns the
    boresight to fit them. With per-scene pose corrections the boresight stays at the truth
    (the scenes' positions only move the lever arm, by their prior-weighted mean)."""
    traj, _ = _scenes()
    planes = _plates(traj, noise=0.01)
    rng = np.random.default_rng(3)
    dp = rng.normal(0.0, 0.015, (4, 3))
    est = _perturbed(traj, dp, np.zeros((4, 3)))
    fixed = calibrate(None, est, NOMINAL, planes=planes, pose_sigma=SIGMA)
    re = calibrate(None, est, NOMINAL, planes=planes, pose_sigma=SIGMA, scene_poses=True)
    err_fixed = np.abs(np.subtract(fixed.calibration.boresight_rpy_deg, TRUE.boresight_rpy_deg))
    err_re = np.abs(np.subtract(re.calibration.boresight_rpy_deg, TRUE.boresight_rpy_deg))
    assert err_fixed.max() > 0.01                  # the leak (measured ~0.02-0.05 deg)
    assert err_re.max() < 0.004, err_re
    assert re.scene_corrections is not None and re.scene_corrections.shape == (4, 6)
    # the corrections take the scenes' own errors up to the part that one lever arm
    # explains: corrected position error = R_i (a_true - a_est) in every scene
    t = T0 + np.array([int((i * 10.0 + 1.013) * 1e9) for i in range(4)])
    rot, _, _ = traj.interpolate(t)
    body = rot.inv().apply(dp) + re.scene_corrections[:, :3]     # corrections: base frame
    da = np.subtract(TRUE.lever_arm_m, re.calibration.lever_arm_m)
    assert np.abs(body - da).max() < 0.002, (body, da)
    # the total sigma includes the trajectory prior and covers the lever-arm error
    lever_err = np.abs(np.subtract(re.calibration.lever_arm_m, TRUE.lever_arm_m))
    assert np.all(re.sigma["lever_arm_m"] > 0.005)
    assert np.all(lever_err < 3 * np.asarray(re.sigma["lever_arm_m"]))
    assert np.all(re.sigma["targets_only_lever_arm_m"] < re.sigma["lever_arm_m"] / 5)
    adj = re.as_yaml_dict()["adjustment"]
    assert len(adj["scene_pose_corrections"]) == 5          # columns + 4 scenes
    assert np.asarray(adj["covariance_lever_m_boresight_deg"]).shape == (6, 6)


def test_scene_attitude_errors_pass_into_the_boresight_by_their_mean():
    """An attitude error of the trajectory at a scene is the same, seen from the targets, as
    a boresight error: no adjustment separates them. With random effects the boresight is
    off by the (prior-weighted) mean of the scenes' body-frame attitude errors and the sigma
    says so (sigma ~ prior / sqrt(scenes))."""
    traj, _ = _scenes()
    planes = _plates(traj, noise=0.01)
    rng = np.random.default_rng(8)
    dth = rng.normal(0.0, 0.01, (4, 3))
    est = _perturbed(traj, np.zeros((4, 3)), dth)
    re = calibrate(None, est, NOMINAL, planes=planes, pose_sigma=SIGMA, scene_poses=True)
    err = np.subtract(re.calibration.boresight_rpy_deg, TRUE.boresight_rpy_deg)
    expected = -_body_attitude_error_deg(traj, est)
    assert np.abs(err - expected).max() < 0.002, (err, expected)
    sig = np.asarray(re.sigma["boresight_rpy_deg"])
    assert np.all(sig > 0.01 / np.sqrt(4) * 0.8) and np.all(sig < 0.01)


def test_scene_poses_need_a_prior():
    traj, _ = _scenes()
    planes = _plates(traj, noise=0.01)
    with pytest.raises(ValueError, match="pose_sigma"):
        calibrate(None, traj, NOMINAL, planes=planes, scene_poses=True)
    with pytest.raises(ValueError, match="finite"):
        calibrate(None, traj, NOMINAL, planes=planes, scene_poses=True,
                  pose_sigma=[0.02, 0.02, 0.0, 0.01, 0.01, 0.01])


def test_combine_sessions_weights_and_tests_consistency():
    rng = np.random.default_rng(1)
    truth = np.r_[TRUE.lever_arm_m, TRUE.boresight_rpy_deg]
    sig = np.array([0.01, 0.01, 0.015, 0.01, 0.008, 0.015])
    C = np.tile(np.diag(sig ** 2), (6, 1, 1))
    x = truth + rng.normal(0.0, 1.0, (6, 6)) * sig
    c = combine_sessions(x, C)
    assert c["sessions"] == 6 and c["dof"] == 30
    assert np.allclose(c["value"], x.mean(axis=0))          # equal weights: the mean
    assert np.allclose(c["sigma_formal"], sig / np.sqrt(6))
    assert np.all(np.abs(c["value"] - truth) < 3 * c["sigma"])
    assert 0.3 < c["chi2"] / c["dof"] < 2.0
    # sessions that scatter 3x more than their covariances say: the sigma is scaled up
    wide = combine_sessions(truth + 3.0 * (x - truth), C)
    assert wide["variance_factor"] > 3.0
    assert np.allclose(wide["sigma"], wide["sigma_formal"] * np.sqrt(wide["variance_factor"]))
    # a session with a 4x smaller covariance dominates
    C2 = C.copy()
    C2[0] /= 16.0
    w = combine_sessions(x, C2)
    assert np.all(np.abs(w["value"] - x[0]) < np.abs(c["value"] - x[0]) + 1e-12)
    with pytest.raises(ValueError):
        combine_sessions(x[:1], C[:1])
    with pytest.raises(ValueError):
        combine_sessions(x, np.zeros((6, 6, 6)))


def test_calibrate_combine_cli(tmp_path, capsys):
    traj, _ = _scenes()
    files = []
    for seed in range(3):
        planes = _plates(traj, seed=seed, noise=0.01)
        res = calibrate(None, traj, NOMINAL, planes=planes, pose_sigma=SIGMA,
                        scene_poses=True)
        f = tmp_path / f"s{seed}.yaml"
        f.write_text(yaml.safe_dump(res.as_yaml_dict()))
        files.append(str(f))
    out = tmp_path / "combined.yaml"
    assert cli_main(["calibrate", "--combine", *files, "--out", str(out)]) == 0
    d = yaml.safe_load(out.read_text())
    assert d["combination"]["dof"] == 12 and len(d["combination"]["sessions"]) == 3
    assert np.all(np.abs(np.subtract(d["lever_arm_m"], TRUE.lever_arm_m)) < 0.005)
    assert d["gnss_lever_arm_m"] == list(NOMINAL.gnss_lever_arm_m)
    assert "combined 3 sessions" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("lever_arm_m: [0, 0, 0]\n")
    assert cli_main(["calibrate", "--combine", files[0], str(bad), "--out",
                     str(tmp_path / "x.yaml")]) == 2


def test_pose_correlation_between_scenes_is_not_averaged():
    """A pose error shared by the scenes of one drive (rho -> 1) is a mounting error: the
    boresight sigma then tends to the per-scene prior instead of prior / sqrt(scenes)."""
    traj, _ = _scenes()
    planes = _plates(traj, noise=0.01)
    ind = calibrate(None, traj, NOMINAL, planes=planes, pose_sigma=SIGMA, scene_poses=True)
    cor = calibrate(None, traj, NOMINAL, planes=planes, pose_sigma=SIGMA, scene_poses=True,
                    pose_correlation=0.9)
    s_ind = np.asarray(ind.sigma["boresight_rpy_deg"])
    s_cor = np.asarray(cor.sigma["boresight_rpy_deg"])
    assert np.all(s_cor > 1.5 * s_ind)
    assert np.all(s_cor == pytest.approx(0.01 * np.sqrt(0.9 + 0.1 / 4), rel=0.1))
    with pytest.raises(ValueError, match="pose_correlation"):
        calibrate(None, traj, NOMINAL, planes=planes, pose_sigma=SIGMA, scene_poses=True,
                  pose_correlation=1.0)
