"""Deskew core against exact synthetic ground truth (constant-twist drives)."""

import dataclasses
import pathlib

import numpy as np
import pytest
from pose_msgs import pose_msg_matrix

from lidar_registration import motion
from lidar_registration import motion_synthetic as ms

DATA = pathlib.Path(__file__).resolve().parents[3] / "shared" / "data"
T0 = 1_700_000_000_000_000_000


def _rmse(a, b):
    return float(np.sqrt(np.mean(np.sum((np.asarray(a, float) - b) ** 2, axis=1))))


@pytest.fixture(scope="module")
def scene():
    return ms.make_scene(np.random.default_rng(7), 12000)


def _corrector(drive, start, cfg=None, imu=True, odom=True, imu_drop=None):
    mc = motion.MotionCorrector(cfg or motion.MotionCorrectionConfig())
    if imu:
        for s, w in zip(*drive.imu(start - 200_000_000, start + 300_000_000), strict=True):
            if imu_drop is None or not (imu_drop[0] < s < imu_drop[1]):
                mc.ego.add_imu(int(s), w)
    if odom:
        for s, T, v in zip(*drive.odometry(start - 200_000_000, start + 300_000_000),
                           strict=True):
            mc.ego.add_odometry(int(s), T, v)
    return mc


def _drive(v=(0, 0, 0), w_deg=(0, 0, 0)):
    return ms.SyntheticDrive(v_base=np.asarray(v, float), w_base=np.radians(w_deg),
                             T_base_lidar=ms.make_T_base_lidar(), t0_ns=T0)


CASES = {
    "stationary": ((0, 0, 0), (0, 0, 0)),
    "rotation": ((0, 0, 0), (0, 0, 30)),
    "translation": ((15, 0, 0), (0, 0, 0)),
    "both": ((15, 0.5, 0.2), (3, -2, 30)),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("target", ["start", "middle", "end", "header"])
def test_deskew_matches_truth(scene, case, target):
    drive = _drive(*CASES[case])
    rng = np.random.default_rng(1)
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, rng)
    cfg = motion.MotionCorrectionConfig(target_time=target)
    mc = _corrector(drive, start, cfg)
    res = mc.correct(pts.astype(np.float32), st, np.ones(len(st), bool), start, "field:time",
                     drive.T_base_lidar)
    expected_target = {"start": st.min(), "end": st.max(), "header": start,
                       "middle": st.min() + (st.max() - st.min()) // 2}[target]
    assert res.target_ns == expected_target
    assert res.motion_source == "imu+odom_pose"
    truth = drive.truth_at(pts, st, res.target_ns)
    raw = _rmse(pts, truth)
    err = _rmse(res.points, truth)
    assert err < 2e-3
    if case == "stationary":
        assert raw < 1e-9 and err < 1e-5   # no change (float32 rounding only)
    else:
        assert raw > 0.05 and err < raw / 50


def test_twist_translation_and_exact_mode(scene):
    drive = _drive(*CASES["both"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(2))
    cfg = motion.MotionCorrectionConfig(translation_source="twist", time_quantum_ns=0)
    res = _corrector(drive, start, cfg).correct(pts, st, np.ones(len(st), bool), start,
                                                "field", drive.T_base_lidar)
    assert res.motion_source == "imu+odom_twist"
    assert _rmse(res.points, drive.truth_at(pts, st, res.target_ns)) < 1e-4


def test_odometry_only_and_imu_only(scene):
    drive = _drive(*CASES["both"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(3))
    ok = np.ones(len(st), bool)
    res = _corrector(drive, start, imu=False).correct(pts, st, ok, start, "f",
                                                      drive.T_base_lidar)
    assert res.motion_source == "odom_pose"
    truth = drive.truth_at(pts, st, res.target_ns)
    assert _rmse(res.points, truth) < 5e-3
    # IMU only: rotation corrected, translation (1.5 m per sweep) not: said so
    res = _corrector(drive, start, odom=False).correct(pts, st, ok, start, "f",
                                                       drive.T_base_lidar)
    assert res.motion_source == "imu_only"


def test_imu_gap_during_sweep_uses_odometry_rotation(scene):
    drive = _drive(*CASES["both"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(4))
    mc = _corrector(drive, start, imu_drop=(start + 20_000_000, start + 90_000_000))
    res = mc.correct(pts, st, np.ones(len(st), bool), start, "f", drive.T_base_lidar)
    assert "imu_gap" in res.motion_source and res.warnings
    assert _rmse(res.points, drive.truth_at(pts, st, res.target_ns)) < 5e-3


def test_unsorted_times_give_the_same_points(scene):
    drive = _drive(*CASES["both"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(5))
    perm = np.random.default_rng(0).permutation(len(st))
    ok = np.ones(len(st), bool)
    a = _corrector(drive, start).correct(pts, st, ok, start, "f", drive.T_base_lidar)
    b = _corrector(drive, start).correct(pts[perm], st[perm], ok, start, "f",
                                         drive.T_base_lidar)
    assert a.target_ns == b.target_ns
    np.testing.assert_allclose(b.points, a.points[perm], atol=1e-9)


def test_cloud_spanning_more_than_one_sweep(scene):
    drive = _drive(*CASES["both"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(6), span_s=0.25)
    ok = np.ones(len(st), bool)
    res = _corrector(drive, start).correct(pts, st, ok, start, "f", drive.T_base_lidar)
    assert res.span_s == pytest.approx(0.25, abs=1e-3)
    assert _rmse(res.points, drive.truth_at(pts, st, res.target_ns)) < 3e-3
    cfg = motion.MotionCorrectionConfig(max_sweep_s=0.2)
    with pytest.raises(motion.MotionUnavailable) as exc:
        _corrector(drive, start, cfg).correct(pts, st, ok, start, "f", drive.T_base_lidar)
    assert exc.value.reason == "sweep_too_long"


@pytest.mark.parametrize("direction", ["cw", "ccw"])
@pytest.mark.parametrize("convention", ["start", "middle", "end"])
def test_time_field_absent_uses_azimuth(scene, direction, convention):
    drive = _drive(*CASES["both"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(8), direction=direction,
                          start_azimuth_deg=90.0)
    header = motion.sweep_start_ns(start, 0.1, "start") + {"start": 0, "middle": 50_000_000,
                                                          "end": 100_000_000}[convention]
    cfg = motion.MotionCorrectionConfig(rotation_direction=direction,
                                        sweep_start_azimuth_deg=90.0,
                                        stamp_convention=convention)
    mc = _corrector(drive, start, cfg)
    stamps, valid, source = mc.per_point_times(pts, header, None, None, "none")
    assert source == "azimuth" and valid.all()
    # derived times equal the true firing times except a few points at the sweep seam
    close = np.abs(stamps - st) < 20_000
    assert close.mean() > 0.99
    res = mc.correct(pts, stamps, valid, header, source, drive.T_base_lidar)
    truth = drive.truth_at(pts[close], st[close], res.target_ns)
    assert _rmse(res.points[close], truth) < 3e-3
    # the wrong rotation direction is visibly worse
    wrong = dataclasses.replace(cfg, rotation_direction="ccw" if direction == "cw" else "cw")
    stamps_w, _, _ = motion.MotionCorrector(wrong).per_point_times(pts, header, None, None, "")
    assert np.mean(np.abs(stamps_w - st) < 20_000) < 0.2


def test_column_quantised_azimuth_times():
    cfg = motion.MotionCorrectionConfig(fov_deg=145.0, n_columns=580, rotation_direction="cw",
                                        sweep_start_azimuth_deg=72.5, scan_period_s=0.08)
    az = np.radians(np.linspace(72.5, -72.5, 580, endpoint=False) - 0.05)
    pts = np.column_stack([np.cos(az), np.sin(az), np.zeros(580)]) * 20
    st = motion.azimuth_stamps_ns(pts, 10**9, cfg)
    expected = 10**9 + np.round(np.arange(580) * 0.08e9 / 580).astype(np.int64)
    np.testing.assert_array_equal(st, expected)


def test_constant_velocity_fallback_improves_over_raw(scene):
    drive = _drive((10, 0, 0), (0, 0, 20))
    cfg = motion.MotionCorrectionConfig(cv_voxel_m=0.4)
    mc = motion.MotionCorrector(cfg)
    errs, raws, sources = [], [], []
    rng = np.random.default_rng(9)
    for k in range(5):
        start = T0 + 1_000_000_000 + k * 100_000_000
        pts, st = drive.sweep(scene, start, rng)
        res = mc.correct(pts, st, np.ones(len(st), bool), start, "f", None)
        truth = drive.truth_at(pts, st, res.target_ns)
        errs.append(_rmse(res.points, truth))
        raws.append(_rmse(pts, truth))
        sources.append(res.motion_source)
    assert sources[0] == "constant_velocity(init)" and sources[-1] == "constant_velocity"
    assert errs[0] == pytest.approx(raws[0])
    assert max(errs[2:]) < 0.1 * min(raws[2:])


def test_bad_config_rejected():
    with pytest.raises(ValueError):
        motion.MotionCorrectionConfig(target_time="later")
    with pytest.raises(ValueError):
        motion.MotionCorrectionConfig(scan_period_s=0.0)


def test_no_motion_at_all_without_fallback(scene):
    cfg = motion.MotionCorrectionConfig(constant_velocity_fallback=False)
    pts = np.ones((10, 3))
    st = T0 + np.arange(10) * 1000
    with pytest.raises(motion.MotionUnavailable) as exc:
        motion.MotionCorrector(cfg).correct(pts, st, np.ones(10, bool), T0, "f", None)
    assert exc.value.reason == "no_ego_motion"


def _read_first_cloud(folder):
    from rosbags.highlevel import AnyReader

    from lidar_registration import msgs
    from lidar_registration.msgs import pointcloud2 as pc2
    with AnyReader([folder]) as reader:
        conn = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        for c, _t, raw in reader.messages(connections=conn):
            msg = msgs.deserialize(raw, c.msgtype) if hasattr(msgs, "deserialize") else None
            return msg, pc2


@pytest.mark.parametrize("folder,field,period_s", [
    ("vlp16_velodyne_driver_layout", "time", 0.1),      # 600 rpm
    ("vlp32_autoware_layout", "time_stamp", 0.05),      # this sample spins at 1200 rpm
])
def test_real_clouds_per_point_time_span(folder, field, period_s):
    path = DATA / folder
    if not path.exists():
        pytest.skip("real recordings not present")
    cloud, pc2 = _read_first_cloud(path)
    arr = pc2.read_points(cloud)
    times = pc2.point_stamps_ns(cloud, arr)
    assert times.field == field
    mc = motion.MotionCorrector()
    xyz = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float64)
    header = int(cloud.header.stamp.sec) * 10**9 + int(cloud.header.stamp.nanosec)
    stamps, valid, source = mc.per_point_times(xyz, header, times.stamps_ns, times.valid,
                                               times.source)
    span = (stamps[valid].max() - stamps[valid].min()) * 1e-9
    assert source == f"field:{field}"
    # the times must describe one revolution at the sensor's rate: the azimuth swept
    # over the derived span gives the period (a unit error would be off by 1e3..1e9)
    order = np.argsort(stamps[valid], kind="stable")
    az = np.unwrap(np.arctan2(xyz[valid, 1], xyz[valid, 0])[order])
    swept = abs(az[-1] - az[0])
    period = span * 2 * np.pi / swept
    assert span == pytest.approx(period_s, rel=0.05)
    assert period == pytest.approx(period_s, rel=0.05)
    assert az[-1] < az[0]                  # clockwise seen from above: rotation_direction cw
    # relative to the header stamp (velodyne driver: stamp at the sweep end, negative
    # offsets; nebula: stamp at the sweep start): every time is within one sweep of it
    assert np.all(np.abs(stamps[valid] - header) < 120_000_000)


def test_config_yaml_is_the_dataclass_defaults():
    from lidar_registration import params
    path = pathlib.Path(__file__).resolve().parents[2] / "config" / "motion_correction.yaml"
    flat = params.load_params_file(path, "motion_correction")
    assert params.config_from_dict(motion.MotionCorrectionConfig, flat) == \
        motion.MotionCorrectionConfig()


def test_odom_scale_corrects_a_scaled_odometer(scene):
    drive = _drive(*CASES["translation"])
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(11))
    ok = np.ones(len(st), bool)

    def run(scale):
        mc = motion.MotionCorrector(motion.MotionCorrectionConfig(odom_scale=scale))
        for s, w in zip(*drive.imu(start - 200_000_000, start + 300_000_000), strict=True):
            mc.ego.add_imu(int(s), w)
        for s, T, v in zip(*drive.odometry(start - 200_000_000, start + 300_000_000),
                           strict=True):
            T = T.copy()
            T[:3, 3] /= 1.05                    # the odometer under-reads by 5 %
            mc.ego.add_odometry(int(s), T, v / 1.05)
        res = mc.correct(pts, st, ok, start, "f", drive.T_base_lidar)
        return _rmse(res.points, drive.truth_at(pts, st, res.target_ns))

    assert run(1.05) < 2e-3 < run(1.0)


def _reference_deskew(points, stamps, target, traj, T_bl, T_out, quantum):
    """The deskew written out with per-knot 4x4 matrix products, float64 throughout."""
    t_lo = int(stamps.min())
    q = max(quantum, (int(stamps.max()) - t_lo) // 200_000 + 1)
    knots = t_lo + np.arange((int(stamps.max()) - t_lo) // q + 2, dtype=np.int64) * q
    T_ob, _ = traj.interpolate_T(knots)
    L = T_out @ np.linalg.inv(T_bl) @ np.linalg.inv(traj.pose_T(target))
    A = L @ T_ob @ T_bl
    G = A[(stamps - t_lo + q // 2) // q]
    return np.einsum("nij,nj->ni", G[:, :3, :3], points.astype(float)) + G[:, :3, 3]


@pytest.mark.parametrize("output_base", [False, True])
def test_deskew_points_equals_the_matrix_reference(scene, output_base):
    """The column-wise float32 deskew is the per-knot matrix deskew to float32 round-off."""
    drive = _drive((15, 0.5, 0.2), (3, -2, 30))
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(2))
    pts = pts.astype(np.float32)
    mc = _corrector(drive, start)
    traj, _ = mc.ego.trajectory(int(st.min()), int(st.max()))
    T_bl = drive.T_base_lidar
    T_out = T_bl if output_base else np.eye(4)
    target = int(st.max())
    ref = _reference_deskew(pts, st, target, traj, T_bl, T_out, 10000)
    for p in (pts, np.asfortranarray(pts)):      # C or column-major input
        out = motion.deskew_points(p, st, target, traj, T_bl, T_out if output_base else None)
        assert out.dtype == np.float32 and out.shape == pts.shape
        bound = 4 * 2.0**-24 * (np.abs(pts).max(axis=1) + 5.0)[:, None]
        assert np.all(np.abs(out - ref) <= bound)
    out64 = motion.deskew_points(pts.astype(float), st, target, traj, T_bl,
                                 T_out if output_base else None)
    assert out64.dtype == np.float64
    np.testing.assert_allclose(out64, ref, atol=1e-9)
    # exact mode (one pose per point) against the same matrices per point
    exact = motion.deskew_points(pts.astype(float), st, target, traj, T_bl,
                                 T_out if output_base else None, time_quantum_ns=0)
    A = motion.relative_sweep_poses(traj, st, target, T_bl, T_out if output_base else None)
    T_ob, _ = traj.interpolate_T(st)
    L = T_out @ np.linalg.inv(T_bl) @ np.linalg.inv(traj.pose_T(target))
    np.testing.assert_allclose(A, (L @ T_ob @ T_bl)[:, :3, :4], atol=1e-12)
    np.testing.assert_allclose(
        exact, np.einsum("nij,nj->ni", A[:, :, :3], pts.astype(float)) + A[:, :, 3], atol=1e-9)


def test_imu_integration_is_the_quaternion_product_chain():
    """The per-sample composition on floats is se3.quat_multiply, bit for bit."""
    from scipy.spatial.transform import Rotation

    from lidar_registration import se3
    mc = motion.MotionCorrector()
    rng = np.random.default_rng(9)
    st = T0 + np.arange(40) * 5_000_000
    w = rng.normal(size=(40, 3))
    for s, wi in zip(st, w, strict=True):
        mc.ego.add_imu(int(s), wi)
    stamps, rot = mc.ego._imu_rotation(int(st[0]), int(st[-1]))
    steps = Rotation.from_rotvec(0.5 * (w[:-1] + w[1:]) * (np.diff(st) * 1e-9)[:, None])
    q = [np.array([0.0, 0.0, 0.0, 1.0])]
    for dq in steps.as_quat():
        q.append(se3.quat_multiply(q[-1], dq))
    assert np.array_equal(rot.as_quat(), Rotation.from_quat(np.array(q)).as_quat())


def test_rewrite_time_field_in_place_equals_the_copy():
    dt = np.dtype([("x", "<f4"), ("time", "<f4")])
    arr = np.zeros(50, dt)
    arr["time"] = np.linspace(0, 0.1, 50)
    stamps = 1_000 + np.arange(50, dtype=np.int64) * 2_000_000
    valid = np.ones(50, bool)
    valid[::7] = False
    ref = motion.rewrite_time_field(arr, "time", "relative", stamps, valid, 60_000_000)
    assert np.array_equal(arr["time"], np.linspace(0, 0.1, 50).astype(np.float32))  # copy
    out = motion.rewrite_time_field(arr, "time", "relative", stamps, valid, 60_000_000,
                                    copy=False)
    assert out is arr and np.array_equal(out, ref)


def _odom_samples(drive, start, n=40):
    """Odometry as messages carry it: (stamp, unit quaternion, position, v, w)."""
    from scipy.spatial.transform import Rotation

    st, T, v = drive.odometry(start - 200_000_000, start + 300_000_000)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q[::3] *= -1.7                                   # not unit, other sign: normalised
    w = np.tile(np.radians([0.5, -0.2, 30.0]), (len(st), 1))
    return [(int(s), q[i], T[i, :3, 3], v[i], w[i]) for i, s in enumerate(st[:n])]


@pytest.mark.parametrize("scale", [1.0, 1.07])
def test_add_odometry_quat_stores_the_numbers_of_add_odometry(scale):
    """The batched path (quaternion kept, rotation made when the rows are read) stores
    bit for bit what add_odometry of pose_to_matrix stores, across reads, trims and clears."""
    from lidar_registration import se3

    drive = _drive((12, 0.4, 0.1), (1, -2, 25))
    start = T0 + 1_000_000_000
    cfg = motion.MotionCorrectionConfig(odom_scale=scale, buffer_s=0.3)
    a, b = motion.EgoMotion(cfg), motion.EgoMotion(cfg)
    for k, (s, q, p, v, w) in enumerate(_odom_samples(drive, start)):
        assert a.add_odometry(s, pose_msg_matrix(q, p), v, w)
        assert b.add_odometry_quat(s, se3.normalized_quat(q), p, v, w)
        if k % 7 == 3:                               # read part-way: a batch per read
            for ego in (a, b):
                ego._odom_window(s - 100_000_000, s)
        assert len(b._odom_unconverted) <= len(b.odom.rows)   # bounded without reads
    st_a, rows_a = a._odom_window(0, 2**62)
    st_b, rows_b = b._odom_window(0, 2**62)
    assert np.array_equal(st_a, st_b) and np.array_equal(rows_a, rows_b)
    # rejections as add_odometry's: a repeated stamp, a non-finite value
    s, q, p, v, w = _odom_samples(drive, start)[-1]
    assert not b.add_odometry_quat(s, se3.normalized_quat(q), p, v, w)
    assert not b.add_odometry_quat(s + 10**9, se3.normalized_quat(q), p, v, w * np.nan)
    b.clear()
    assert not b._odom_unconverted and not b.has_odom


def test_sparse_firing_times_give_the_points_of_the_whole_grid(scene):
    """Poses only at the grid times some point takes (a sensor firing all its lasers at
    once): the points are those of the per-point pose at each point's grid time, bit for
    bit, for times in order or not."""
    drive = _drive((15, 0.5, 0.2), (3, -2, 30))
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(2))
    pts = pts.astype(np.float32)
    st = start + (st - start) // 55_296 * 55_296      # 1,808 firings of 55 us per sweep
    order = np.argsort(st, kind="stable")
    pts, st = pts[order], st[order]
    mc = _corrector(drive, start)
    traj, _ = mc.ego.trajectory(int(st.min()), int(st.max()))
    T_bl = drive.T_base_lidar
    target = int(st.max())
    q = 10000
    t_lo = int(st.min())
    knot_of_point = t_lo + (st - t_lo + q // 2) // q * q
    L, _ = motion._left_right_factors(traj, target, T_bl, None)
    G = traj.chain_cols(knot_of_point, L, T_bl).astype(np.float32)   # one pose per point
    ref = np.empty((3, len(pts)), np.float32).T
    motion._apply_cols(G, pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), ref)
    out = motion.deskew_points(pts, st, target, traj, T_bl)
    assert np.array_equal(out, ref)
    perm = np.random.default_rng(5).permutation(len(pts))             # times not in order
    out_u = motion.deskew_points(pts[perm], st[perm], target, traj, T_bl)
    assert np.array_equal(out_u, ref[perm])


def test_extrinsics_cache_follows_a_changed_transform(scene):
    """T_out T_bl^-1 is kept between sweeps: a new base_link -> lidar (or output frame)
    gives the points of a fresh computation."""
    drive = _drive((10, 0, 0), (0, 0, 20))
    start = T0 + 1_000_000_000
    pts, st = drive.sweep(scene, start, np.random.default_rng(3))
    mc = _corrector(drive, start)
    traj, _ = mc.ego.trajectory(int(st.min()), int(st.max()))
    T_a = drive.T_base_lidar
    T_b = T_a.copy()
    T_b[:3, 3] += [0.3, -0.1, 0.2]
    target = int(st.max())
    outs = {}
    for T_bl, T_out in ((T_a, None), (T_b, None), (T_b, T_b), (T_a, None)):
        out = motion.deskew_points(pts, st, target, traj, T_bl, T_out)
        motion._OUT_BL_INV = None                     # forget: the fresh computation
        fresh = motion.deskew_points(pts, st, target, traj, T_bl, T_out)
        assert np.array_equal(out, fresh)
        outs.setdefault(T_bl.tobytes() + (b"" if T_out is None else T_out.tobytes()), out)
    assert len(outs) == 3
    a, b = list(outs.values())[:2]
    assert np.abs(a - b).max() > 1e-3               # the lever arm changed the points
