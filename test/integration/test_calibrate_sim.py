"""End to end: `calibrate` recovers the simulator's TRUE lever arm and boresight.

A calibration drive (urban, vlp16, `stops=3` scene: the start + two 8 s stops reached in 66 s
at headings 0 / 70 / -20 deg, 15 signalised plates per scene, nine of them 0.9 m plates tilted
and turned away from the line of sight) is simulated; `process` (the georeference node,
RTS-smoothed) produces the trajectory with the NOMINAL LiDAR mounting and the surveyed antenna
lever arm; `calibrate` starts from the nominal calibration, segments each plate's returns in
the noisy scans (high-intensity returns near the predicted position) and adjusts one
point-to-plane equation per return against the surveyed plate planes. Truth:
`truth/calibration_true.yaml` (never given to the commands).

Two trajectories: the simulator's true one isolates what `calibrate` itself determines (target
measurement + adjustment: the issue's 0.01 m / 0.01 deg are asserted); the fused RTK one (the
calibration procedure: Gauss-Markov GNSS state + ZUPT and no uncalibrated odometer speed in the
fusion, scene poses as random effects in the adjustment) adds the trajectory's own error at
the scenes (~1 cm, 0.005-0.015 deg, passed 1:1 into the calibration) and is asserted at what
one session meets, with sigmas that include it (the 0.01 deg per axis needs several sessions
combined: docs/GEOREFERENCE.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from lidar_registration.cli import main as cli_main
from lidar_registration.sim import SimConfig, simulate_drive, write_drive

LEVER_TOL_M = 0.01       # issue 4: lever arm within 0.01 m per axis
BORE_TOL_DEG = 0.01      # issue 4: boresight within 0.01 deg per axis


def _errors(out: Path, true: dict):
    res = yaml.safe_load(out.read_text())
    adj = res["adjustment"]
    lever_err = np.abs(np.subtract(res["lever_arm_m"], true["lever_arm_m"]))
    bore_err = np.abs(np.subtract(res["boresight_rpy_deg"], true["boresight_rpy_deg"]))
    print(out.name, "lever err (m)", lever_err, "sigma", adj["sigma"]["lever_arm_m"])
    print(out.name, "boresight err (deg)", bore_err, "sigma", adj["sigma"]["boresight_rpy_deg"])
    return adj, lever_err, bore_err


@pytest.mark.slow
def test_calibrate_recovers_true_mounting_on_simulated_calibration_drive(tmp_path: Path):
    cfg = SimConfig(scenario="urban", sensor="vlp16", duration_s=66.0, seed=3, stops=3,
                    stop_duration_s=8.0, speed_mps=16.0, lidar_rate_hz=5.0,
                    horizontal_resolution_deg=0.4)
    drive_dir = tmp_path / "drive"
    write_drive(simulate_drive(cfg), drive_dir)
    truth = drive_dir / "truth"
    true = yaml.safe_load((truth / "calibration_true.yaml").read_text())
    nominal = yaml.safe_load((truth / "calibration_nominal.yaml").read_text())
    # The antenna lever arm is surveyed separately (tape / total station): the control
    # points only see the LiDAR relative to the trajectory's reference point, so an error
    # in the antenna lever arm would pass 1:1 into the LiDAR lever arm.
    start = dict(nominal, gnss_lever_arm_m=true["gnss_lever_arm_m"])
    start_yaml = tmp_path / "start.yaml"
    start_yaml.write_text(yaml.safe_dump(start))
    nom_lever_err = np.abs(np.subtract(nominal["lever_arm_m"], true["lever_arm_m"]))
    nom_bore_err = np.abs(np.subtract(nominal["boresight_rpy_deg"], true["boresight_rpy_deg"]))
    assert nom_lever_err.max() > 0.03 and nom_bore_err.max() > 0.3   # a real correction

    # 1. the true trajectory: what the target measurement and the adjustment achieve
    out = tmp_path / "cal_true_traj.yaml"
    assert cli_main(["calibrate", "--truth", str(truth), "--trajectory",
                     str(truth / "poses_base.tum"), "--bag", str(drive_dir), "--initial",
                     str(start_yaml), "--out", str(out)]) == 0
    adj, lever_err, bore_err = _errors(out, true)
    assert adj["converged"] and adj["plane_points"] > 8000          # every plate return
    assert 0.7 < adj["a_posteriori_sigma0"] < 1.3                  # the range noise model
    # Measured: lever arm 0.3 / 0.0 / 0.3 mm, boresight 0.006 / 0.002 / 0.004 deg.
    assert np.all(lever_err <= LEVER_TOL_M), lever_err
    assert np.all(bore_err <= BORE_TOL_DEG), bore_err
    assert np.all(lever_err < 4 * np.asarray(adj["sigma"]["lever_arm_m"]) + 1e-3)
    assert np.all(bore_err < 4 * np.asarray(adj["sigma"]["boresight_rpy_deg"]) + 2e-3)

    # 2. the fused RTS trajectory (what a user has), by the calibration procedure of
    # docs/GEOREFERENCE.md: the fusion told the receiver's error correlation (Gauss-Markov
    # state, RTK tau 2 s) and the stops (ZUPT), and not using the odometer speed while its
    # scale is the uncalibrated nominal one (1.5 % off: in the underpass outage it would
    # leave the start scene 5-9 cm / 0.07 deg off and a roll bias at the stops); each scene's
    # pose error adjusted as a random effect with the trajectory's prior (trajectory.csv
    # floored by the receiver spec 2 cm / 3 cm and 0.01 deg).
    run_dir = tmp_path / "run"
    assert cli_main(["process", str(drive_dir), "--out", str(run_dir), "--nodes",
                     "georeference", "--calibration", str(start_yaml), "-p",
                     "georeference.offline_smoothing=true", "-p",
                     "georeference.fusion.gnss_error_tau_s=2.0", "-p",
                     "georeference.fusion.zupt_speed_mps=0.01", "-p",
                     "georeference.fusion.odometry_mode=never", "--no-progress",
                     "--no-report"]) == 0
    out = tmp_path / "cal.yaml"
    assert cli_main(["calibrate", "--truth", str(truth), "--trajectory",
                     str(run_dir / "trajectory.tum"), "--bag", str(drive_dir), "--initial",
                     str(start_yaml), "--pose-sigma", "0.02", "0.03", "0.01", "--scene-poses",
                     "--out", str(out)]) == 0
    adj, lever_err, bore_err = _errors(out, true)
    assert adj["converged"] and len(adj["scene_pose_corrections"]) == 4   # columns + 3
    # Measured on this drive (seed 3): lever arm 2.9 / 2.1 / 1.7 mm (sigma 12 / 12 / 17),
    # boresight 0.009 / 0.008 / 0.002 deg (sigma 0.008 / 0.007 / 0.014). Over ten seeds one
    # session meets 0.01 deg on all axes in 5 (rms 0.0065 / 0.0044 / 0.0085 deg): the tilt
    # error that the trajectory shares between the scenes of one drive is a boresight error
    # to the targets; the 0.01 m / 0.01 deg per axis is met by combining three to
    # five sessions (`calibrate --combine`, docs/GEOREFERENCE.md). Asserted per session: the
    # lever arm within 0.01 m, the boresight within 1.5x the tolerance and 30x better
    # than the nominal one, and errors consistent with the sigmas.
    assert np.all(lever_err < LEVER_TOL_M), lever_err
    assert np.all(bore_err < 1.5 * BORE_TOL_DEG), bore_err
    assert np.all(bore_err < nom_bore_err / 30), bore_err
    assert np.all(lever_err < 3 * np.asarray(adj["sigma"]["lever_arm_m"]))
    assert np.all(bore_err < 3 * np.asarray(adj["sigma"]["boresight_rpy_deg"]))
    assert np.all(np.asarray(adj["sigma"]["targets_only_lever_arm_m"])
                  < np.asarray(adj["sigma"]["lever_arm_m"]) / 5)  # the trajectory dominates
