"""Simulator output: the bag (layouts, topics, stamps), the truth folder and its loader,
the command line and determinism."""

from __future__ import annotations

import argparse
import hashlib
import json

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.evaluation.truth import load_truth
from lidar_registration.io.bags import BagReader
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.sim import SimConfig, simulate_drive, write_drive

#: fingerprint of SimConfig(duration_s=1.0, seed=42, horizontal_resolution_deg=1.0):
#: regenerate with ``fingerprint(simulate_drive(cfg))`` only when the simulator's physics
#: deliberately change, and say so in the commit. Compared with tolerances, not bit for
#: bit: numpy's SIMD transcendental functions (SVML on AVX-512 machines) and the ray
#: caster differ in the last bits between CPUs; the exact digest is checked within a run.
FINGERPRINT_SEED42 = {
    "scans": 9, "points": 34296, "points_mean": [0.202265, 0.690064, 0.006406],
    "range_mean": 12.550703, "intensity_mean": 52.062544,
    "gyro_mean": [1.06e-06, -3.9079e-05, -1.9222e-05],
    "accel_mean": [0.304910605, 0.075291502, 9.811627262],
    "llh_mean": [48.135085267, 11.582330015, 522.651896127], "odom_mean": [0.0, 0.0]}


def fingerprint(drive) -> dict:
    pts = np.concatenate([s.points_lidar for s in drive.scans]).astype(float)
    return {"scans": len(drive.scans), "points": int(len(pts)),
            "points_mean": pts.mean(0).tolist(),
            "range_mean": float(np.concatenate([s.true_range_m for s in drive.scans]).mean()),
            "intensity_mean": float(np.concatenate([s.intensity for s in drive.scans])
                                    .astype(float).mean()),
            "gyro_mean": drive.imu.gyro.mean(0).tolist(),
            "accel_mean": drive.imu.accel.mean(0).tolist(),
            "llh_mean": np.nanmean(drive.gnss.llh, 0).tolist(),
            "odom_mean": drive.odom.xy.mean(0).tolist()}


def digest(drive) -> str:
    """sha256 over everything the drive publishes and its per-point truth."""
    h = hashlib.sha256()
    for s in drive.scans:
        for a in (s.points_lidar, s.intensity, s.ring, s.rel_time_ns, s.label,
                  s.true_range_m.astype(np.float32)):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(str(s.stamp_ns).encode())
    for a in (drive.imu.gyro, drive.imu.accel, np.nan_to_num(drive.gnss.llh), drive.odom.xy):
        h.update(np.round(a, 9).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def drive_dir(tmp_path_factory):
    """2 s urban vlp16 with full truth and an extra outage, written to disk."""
    out = tmp_path_factory.mktemp("sim")
    cfg = SimConfig(duration_s=2.0, seed=3, full_truth=True, horizontal_resolution_deg=0.8,
                    stationary_start_s=0.5, gnss_outages=((1.0, 0.5),))
    drive = simulate_drive(cfg)
    write_drive(drive, out)
    return out, drive


def _messages(path, topic):
    return [m.message() for m in BagReader(path).messages([topic])]


def test_bag_topics_rates_and_static_tf(drive_dir):
    out, drive = drive_dir
    topics = BagReader(out).topics()
    for name, typ in [("/points", "sensor_msgs/msg/PointCloud2"), ("/imu/data",
                      "sensor_msgs/msg/Imu"), ("/gnss/fix", "sensor_msgs/msg/NavSatFix"),
                      ("/gnss/vel", "geometry_msgs/msg/TwistWithCovarianceStamped"),
                      ("/odom", "nav_msgs/msg/Odometry"),
                      ("/tf_static", "tf2_msgs/msg/TFMessage")]:
        assert topics[name].typename == typ
    assert topics["/imu/data"].count == 400 and topics["/gnss/fix"].count == 20
    assert topics["/tf_static"].count == 1
    tf = _messages(out, "/tf_static")[0]
    from lidar_registration.msgs.convert import transform_to_matrix
    by_child = {t.child_frame_id: (t.header.frame_id, transform_to_matrix(t.transform))
                for t in tf.transforms}
    assert by_child["lidar"][0] == "base_link"
    assert np.allclose(by_child["lidar"][1], drive.T_base_lidar, atol=1e-9)
    assert np.allclose(by_child["gnss"][1][:3, 3], drive.calibration.gnss_lever_arm_m)
    assert (out / "metadata.yaml").exists()


def test_imu_messages_carry_the_measurements(drive_dir):
    out, drive = drive_dir
    imu = _messages(out, "/imu/data")
    assert imu[0].header.frame_id == "base_link"
    assert imu[0].orientation_covariance[0] == -1.0
    gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
                     for m in imu])
    stamps = np.array([msgs.stamp_to_ns(m.header.stamp) for m in imu])
    assert np.allclose(gyro, drive.imu.gyro)
    assert np.all(np.diff(stamps) == 5_000_000)


def test_gnss_nofix_during_outage_and_covariance(drive_dir):
    out, drive = drive_dir
    fixes = _messages(out, "/gnss/fix")
    truth = load_truth(out)
    stamps = np.array([msgs.stamp_to_ns(m.header.stamp) for m in fixes])
    status = np.array([m.status.status for m in fixes])
    in_out = truth.in_outage(stamps)
    assert in_out.sum() == 5                               # the requested 1.0 s + 0.5 s
    assert np.all(status[in_out] == -1) and np.all(status[~in_out] == 2)
    assert all(np.isnan(m.latitude) for m, o in zip(fixes, in_out) if o)
    good = fixes[int(np.flatnonzero(~in_out)[0])]
    assert good.position_covariance_type == 2
    assert np.sqrt(good.position_covariance[0]) == pytest.approx(0.02)


def test_points_layout_and_times_against_truth(drive_dir):
    out, drive = drive_dir
    truth = load_truth(out)
    clouds = _messages(out, "/points")
    assert len(clouds) == truth.n_scans
    c = clouds[3]
    assert c.point_step == 22 and c.header.frame_id == "lidar" and c.is_dense
    assert [f.name for f in c.fields] == ["x", "y", "z", "intensity", "ring", "time"]
    times = pc2.point_stamps_ns(c)
    assert times.source.startswith("field")
    st = truth.scan_by_stamp(msgs.stamp_to_ns(c.header.stamp), tolerance_ns=0)
    assert st is not None and len(st) == c.width
    # LiDAR clock + offset = true clock (within the float32 rounding of the time field).
    assert np.max(np.abs(times.stamps_ns + truth.lidar_clock_offset_ns - st.point_stamps_ns)) < 50
    xyz, _ = pc2.read_xyz(c)
    rng = np.linalg.norm(xyz, axis=1)
    assert np.std(rng - st.true_range_m) == pytest.approx(0.015, rel=0.1)


def test_truth_reconstruction_matches_stored_hits(drive_dir):
    out, _ = drive_dir
    truth = load_truth(out / "truth")
    worst = max(np.abs(truth.reconstruct_hit_enu(k) - truth.hit_enu(k)).max()
                for k in range(truth.n_scans))
    assert worst < 1e-3


def test_truth_poses_and_calibration(drive_dir):
    out, drive = drive_dir
    truth = load_truth(out)
    t_s = np.array([0.3, 1.234567, 1.9])
    stamps = drive.t_to_ns(t_s)
    R, p = truth.pose_at(stamps, "base")
    assert np.allclose(p, drive.trajectory.position(t_s), atol=1e-5)
    assert np.all((R.inv() * drive.trajectory.rotation(t_s)).magnitude() < 1e-6)
    T_l = truth.T_map(stamps, "lidar")
    assert np.allclose(T_l, drive.trajectory.pose_matrices(t_s) @ drive.T_base_lidar, atol=1e-5)
    nominal = truth.calibration_nominal
    err_lever = np.abs(np.subtract(nominal["lever_arm_m"], truth.calibration_true["lever_arm_m"]))
    assert 0.01 < err_lever.max() < 0.1
    assert truth.calibration_true["lidar_clock_offset_s"] > 0.001
    with pytest.raises(ValueError):
        truth.pose_at([drive.t_to_ns(100.0)])


def test_scenario_json_and_objects(drive_dir):
    out, drive = drive_dir
    scen = json.loads((out / "truth" / "scenario.json").read_text())
    for key in ("scenario", "sensor", "seed", "duration_s", "origin", "gnss_outages_ns",
                "planes", "topics"):
        assert key in scen
    truth = load_truth(out)
    lab = truth.scan(truth.n_scans - 1).label
    ids = {o["id"] for o in truth.objects(truth.n_scans - 1) if o["n_returns"] > 0}
    assert ids == set((np.unique(lab[lab >= 1000]) - 1000).tolist())


def test_4layer_layout_has_no_time_field_and_column_time():
    drive = simulate_drive(SimConfig(sensor="4layer", duration_s=0.5, seed=1,
                                     stationary_start_s=0.0, initial_speed_mps=8.0))
    from lidar_registration.sim.writer import scan_array
    arr = scan_array(drive.scans[0], "4layer", "velodyne")
    assert arr.dtype.itemsize == 20 and "time" not in arr.dtype.names
    cloud = pc2.create_cloud_from_array(msgs.make_header(0, "lidar"), arr)
    assert pc2.point_stamps_ns(cloud).stamps_ns is None
    scan = drive.scans[0]
    col_dt_ns = drive.lidar.period_s / drive.lidar.n_columns * 1e9
    assert np.allclose(scan.rel_time_ns, scan.column * col_dt_ns, atol=1)
    assert set(np.unique(scan.ring)) <= {0, 1, 2, 3} and scan.column.max() < 580


def test_ouster_layout_time_is_uint32_ns():
    drive = simulate_drive(SimConfig(duration_s=0.3, seed=1, layout="ouster",
                                     horizontal_resolution_deg=2.0, stationary_start_s=0.0))
    from lidar_registration.sim.writer import scan_array
    arr = scan_array(drive.scans[0], "vlp16", "ouster")
    cloud = pc2.create_cloud_from_array(msgs.make_header(drive.scans[0].stamp_ns, "lidar"), arr)
    times = pc2.point_stamps_ns(cloud)
    assert np.array_equal(times.stamps_ns - drive.scans[0].stamp_ns, drive.scans[0].rel_time_ns)


def test_tunnel_blocks_gnss():
    drive = simulate_drive(SimConfig(sensor="4layer", duration_s=9.0, seed=2))
    assert len(drive.gnss_outages_s) == 1
    t0, t1 = drive.gnss_outages_s[0]
    assert 2.0 < t1 - t0 < 6.0
    # the antenna is under the slab at the outage's start
    inside = (drive.gnss.t_s > t0 + 0.1) & (drive.gnss.t_s < t1 - 1.2)
    assert inside.any() and not drive.gnss.valid[inside].any()
    assert drive.gnss.valid[drive.gnss.t_s < t0 - 0.2].all()


def test_simulate_command(tmp_path, capsys):
    from lidar_registration.commands import simulate
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    args = parser.parse_args(["--scenario", "corridor", "--sensor", "vlp16", "--duration", "0.6",
                              "--seed", "4", "--horizontal-resolution", "2", "--out",
                              str(tmp_path), "--gnss-outage", "0.1:0.2",
                              "--gnss-outage-mode", "silent"])
    assert simulate.run(args) == 0
    truth = load_truth(tmp_path)
    assert truth.scenario["scenario"] == "corridor" and len(truth.planes) >= 8
    fixes = _messages(tmp_path, "/gnss/fix")
    assert len(fixes) == 4                                  # 6 epochs, 2 silent
    bad = parser.parse_args(["--out", str(tmp_path), "--speed", "100"])
    assert simulate.run(bad) == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "x", "--gnss-outage", "abc"])


def test_two_passes_share_the_world(tmp_path):
    from lidar_registration.commands import simulate
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    args = parser.parse_args(["--duration", "0.4", "--horizontal-resolution", "3", "--out",
                              str(tmp_path), "--passes", "2", "--pass-offset", "1,2,0,0"])
    assert simulate.run(args) == 0
    a, b = load_truth(tmp_path), load_truth(tmp_path / "pass2")
    assert (tmp_path / "truth" / "scene.ply").read_bytes() == \
        (tmp_path / "pass2" / "truth" / "scene.ply").read_bytes()
    assert b.scenario["gnss_frame_offset"] == [1.0, 2.0, 0.0, 0.0]
    _, pa = a.pose_at(a.poses_stamps_ns[:1])
    _, pb = b.pose_at(b.poses_stamps_ns[:1])
    assert abs(np.linalg.norm(pb - pa) - 1.0) < 0.05       # one lane-offset metre apart


def test_determinism_digest():
    cfg = SimConfig(duration_s=1.0, seed=42, horizontal_resolution_deg=1.0)
    d1 = digest(simulate_drive(cfg))
    assert d1 == digest(simulate_drive(cfg))
    assert d1 != digest(simulate_drive(cfg.replace(seed=43)))
    fp, ref = fingerprint(simulate_drive(cfg)), FINGERPRINT_SEED42
    assert fp["scans"] == ref["scans"]
    assert abs(fp["points"] - ref["points"]) <= 0.002 * ref["points"]
    tolerances = {"points_mean": 2e-3, "range_mean": 1e-3, "intensity_mean": 0.05,
                  "gyro_mean": 1e-8, "accel_mean": 1e-7, "llh_mean": 1e-8, "odom_mean": 1e-6}
    for key, atol in tolerances.items():
        np.testing.assert_allclose(fp[key], ref[key], rtol=0, atol=atol, err_msg=key)


def test_published_ranges_equal_mesh_distances_from_truth_files(drive_dir):
    """Independent path: cast each published point's ray from the truth TUM pose (LiDAR
    clock + true offset) against scene.ply; the range must agree within the noise."""
    import open3d as o3d

    out, drive = drive_dir
    truth = load_truth(out)
    mesh = o3d.t.io.read_triangle_mesh(str(out / "truth" / "scene.ply"))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    moving_labels = [1000 + o.id for o in drive.world.moving_objects]
    resid = []
    for c in _messages(out, "/points")[::4]:
        times = pc2.point_stamps_ns(c).stamps_ns + truth.lidar_clock_offset_ns
        xyz, _ = pc2.read_xyz(c)
        st = truth.scan_by_stamp(msgs.stamp_to_ns(c.header.stamp))
        keep = ~np.isin(st.label, moving_labels)
        R, t = truth.pose_at(times[keep], "lidar")
        rng = np.linalg.norm(xyz[keep], axis=1)
        d = R.apply(xyz[keep] / rng[:, None])
        rays = np.concatenate([t, d], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        resid.append(rng - hit)
    resid = np.concatenate(resid)
    # A grazing ray's noisy direction may meet another surface: judge the bulk robustly.
    mad_sigma = 1.4826 * np.median(np.abs(resid - np.median(resid)))
    assert mad_sigma == pytest.approx(drive.lidar.range_sigma_m, rel=0.15)
    assert abs(np.median(resid)) < 0.002
    assert np.mean(np.abs(resid) < 5 * drive.lidar.range_sigma_m) > 0.995


def test_hdl64_pattern_and_one_highway_sweep():
    drive = simulate_drive(SimConfig(scenario="highway", sensor="hdl64", duration_s=0.13,
                                     seed=1, stationary_start_s=0.0, initial_speed_mps=20.0))
    lid = drive.lidar
    assert (lid.n_columns, lid.n_lasers) == (2160, 64)
    assert len(drive.scans) == 1
    scan = drive.scans[0]
    assert set(np.unique(scan.ring)) == set(range(64))
    assert 0.3 * 2160 * 64 < len(scan.true_range_m) <= 2160 * 64
    assert np.any(scan.label >= 1000)                     # traffic is seen
