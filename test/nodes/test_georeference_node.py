"""georeference node on the replay backend with a synthetic drive and known map points."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
import gnss_synth as gs  # noqa: E402

from lidar_registration import msgs  # noqa: E402
from lidar_registration.geodesy import Datum, LocalFrame  # noqa: E402
from lidar_registration.georeference import CalibrationConfig  # noqa: E402
from lidar_registration.georeference_products import read_trajectory_tum  # noqa: E402
from lidar_registration.msgs import convert  # noqa: E402
from lidar_registration.msgs import pointcloud2 as pc2  # noqa: E402
from lidar_registration.nodes.georeference import GeoreferenceNode  # noqa: E402
from lidar_registration.runtime import Node, QoS  # noqa: E402
from lidar_registration.runtime.replay import ReplayContext  # noqa: E402
from lidar_registration.se3 import PoseTrajectory  # noqa: E402

DATUM = Datum(48.1351, 11.5820, 520.0)
CAL = CalibrationConfig(lever_arm_m=[0.42, -0.18, 1.35], boresight_rpy_deg=[0.35, -0.25, 0.45],
                        gnss_lever_arm_m=[-0.35, 0.12, 1.25])
VELODYNE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                     "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                     "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
FUSION = {"fusion.accel_noise": 0.005, "fusion.gyro_noise": 1e-4,  # an ideal IMU: tight priors
          "fusion.init_accel_bias_sigma": 0.005, "fusion.init_gyro_bias_sigma": 5e-5}


def _imu(stamp, a, w):
    z = np.zeros(9)
    no = z.copy()
    no[0] = -1.0
    return msgs.Imu(header=msgs.make_header(int(stamp), "base_link"),
                    orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=no, angular_velocity=convert.vector3(w),
                    angular_velocity_covariance=z, linear_acceleration=convert.vector3(a),
                    linear_acceleration_covariance=z)


def _fix(stamp, lat, lon, h, sigma, status=2, ctype=2):
    Status = msgs.get_type("sensor_msgs/msg/NavSatStatus")
    return msgs.NavSatFix(header=msgs.make_header(int(stamp), "gnss"),
                          status=Status(status=status, service=1), latitude=float(lat),
                          longitude=float(lon), altitude=float(h),
                          position_covariance=np.diag([sigma ** 2] * 3).reshape(9),
                          position_covariance_type=ctype)


class _Drive:
    """Synthetic drive + map points seen by a LiDAR with the CAL mounting."""

    def __init__(self, duration=12.0, seed=3):
        self.sy = gs.make(gs.turning(speed=8.0, radius=40.0, straight_s=3.0),
                          duration_s=duration, imu_hz=100.0, fix_hz=5.0, fix_sigma=0.01,
                          gnss_lever=CAL.gnss_lever_arm_m, seed=seed)
        self.truth = PoseTrajectory(self.sy.truth_t_ns, Rotation.from_matrix(self.sy.truth_R),
                                    self.sy.truth_p)
        self.frame = LocalFrame(DATUM)
        rng = np.random.default_rng(seed)
        self.rng = rng

    def cloud(self, header_ns, n=1500):
        """Points whose map position is known: random map points near the vehicle."""
        rng = self.rng
        rel = rng.uniform(0.0, 0.099, n)
        stamps = header_ns + np.round(rel * 1e9).astype(np.int64)
        rot, tr, _ = self.truth.interpolate(stamps)
        p_lidar = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n),
                                   rng.uniform(-2, 4, n)])
        T = CAL.T_base_lidar
        p_map = rot.apply(p_lidar @ T[:3, :3].T + T[:3, 3]) + tr
        arr = np.zeros(n, VELODYNE)
        arr["x"], arr["y"], arr["z"] = p_lidar.T
        arr["intensity"] = np.arange(n) % 255
        arr["ring"] = np.arange(n) % 16
        arr["time"] = rel.astype(np.float32)
        # float32 storage of the LiDAR points and times: the reference uses the same values
        p_l32 = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(float)
        st32 = header_ns + np.round(arr["time"].astype(np.float64) * 1e9).astype(np.int64)
        rot, tr, _ = self.truth.interpolate(st32)
        p_map = rot.apply(p_l32 @ T[:3, :3].T + T[:3, 3]) + tr
        return pc2.create_cloud_from_array(msgs.make_header(header_ns, "lidar"), arr), p_map

    def events(self, cloud_every_s=1.0, fix_override=None):
        sy = self.sy
        ev = [(int(t), 1, "imu", i) for i, t in enumerate(sy.imu_t_ns)]
        ev += [(int(t) + 20_000_000, 2, "fix", i) for i, t in enumerate(sy.fix_t_ns)]
        t_end = int(sy.imu_t_ns[-1])
        k = 1
        while gs.T0_NS + int(k * cloud_every_s * 1e9) + 200_000_000 < t_end:
            ev.append((gs.T0_NS + int(k * cloud_every_s * 1e9) + 103_000_000, 3, "points",
                       gs.T0_NS + int(k * cloud_every_s * 1e9)))
            k += 1
        ev.sort()
        return ev


def _run(params=None, drive=None, bad=None, tf=True):
    drive = drive or _Drive()
    ctx = ReplayContext()
    over = dict(FUSION)
    if not tf:
        over.update({f"calibration.{k}": v for k, v in CAL.as_dict().items()})
    over.update(params or {})
    node = GeoreferenceNode(context=ctx, parameter_overrides=over)
    probe = Node("probe", context=ctx)
    out, odo = [], []
    probe.create_subscription("sensor_msgs/msg/PointCloud2", "/points/georeferenced",
                              out.append, QoS.default())
    probe.create_subscription("nav_msgs/msg/Odometry", "/odometry/georeferenced", odo.append,
                              QoS.default(100))
    sy = drive.sy
    if tf:
        T_bg = np.eye(4)
        T_bg[:3, 3] = CAL.gnss_lever_arm_m
        msg = convert.make_tf_message([
            convert.make_transform_stamped(CAL.T_base_lidar, "base_link", "lidar", gs.T0_NS),
            convert.make_transform_stamped(T_bg, "base_link", "gnss", gs.T0_NS)])
        ctx.inject("/tf_static", "tf2_msgs/msg/TFMessage", msg, gs.T0_NS)
    lat, lon, h = drive.frame.from_map(sy.fix_enu)
    expected = {}
    for t_log, _, kind, i in drive.events():
        if kind == "imu":
            ctx.inject("/imu/data", "sensor_msgs/msg/Imu",
                       _imu(sy.imu_t_ns[i], sy.accel[i], sy.gyro[i]), t_log)
        elif kind == "fix":
            ctx.inject("/gnss/fix", "sensor_msgs/msg/NavSatFix",
                       _fix(sy.fix_t_ns[i], lat[i], lon[i], h[i], sy.fix_sigma), t_log)
        else:
            cloud, p_map = drive.cloud(i)
            expected[i] = p_map
            ctx.inject("/points", "sensor_msgs/msg/PointCloud2", cloud, t_log)
        if bad is not None:
            bad(ctx, t_log, kind)
    return node, ctx, out, odo, expected


@pytest.fixture(scope="module")
def tf_run():
    return _run()


def test_points_georeferenced_at_their_own_time(tf_run):
    node, ctx, out, odo, expected = tf_run
    assert node.mounting_source == "tf_static"
    assert len(out) >= 7
    errs = []
    for cloud in out:
        stamp = msgs.stamp_to_ns(cloud.header.stamp)
        arr = pc2.read_points(cloud)
        assert cloud.header.frame_id == "map"
        assert arr.dtype.names[:3] == ("x", "y", "z") and "t_abs" in arr.dtype.names
        assert {"intensity", "ring", "time"} <= set(arr.dtype.names)
        exp = expected[stamp]
        assert len(arr) == len(exp)
        assert np.array_equal(arr["ring"], np.arange(len(arr)) % 16)  # order kept
        # the node's map frame has its datum at the first fix: compare in that frame
        frame = LocalFrame.parse_header_line(node.out_frame.header_line())
        got = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
        errs.append(frame.convert_to(LocalFrame(DATUM), got) - exp)
        t_abs = arr["t_abs"]
        assert abs(t_abs[0] - (stamp * 1e-9 + float(arr["time"][0]))) < 2e-6
    err = np.concatenate(errs)
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    assert np.all(rms < 0.05), rms
    # ignoring the mounting would be off by the lever arm: the comparison can fail
    assert np.linalg.norm(CAL.lever_arm_m) > 1.0
    assert odo and odo[-1].header.frame_id == "map" and odo[-1].child_frame_id == "base_link"
    cov = np.asarray(odo[-1].pose.covariance).reshape(6, 6)
    assert np.all(np.diag(cov) > 0)


def test_accounting_diagnostics_and_products(tf_run, tmp_path):
    node, ctx, out, odo, expected = tf_run
    products = node.finalize(tmp_path)
    assert node.inputs.balanced()
    acc = node.inputs.as_dict()
    assert acc["points"]["used"] == len(out)
    node.update_diagnostics()
    d = node.diagnostics.as_dict()
    text = str(d)
    for key in ("fix_status", "outage_age_s", "position_sigma_m", "clouds_waiting",
                "clouds_rejected", "map_frame"):
        assert key in text
    assert products["trajectory_tum"] == "trajectory.tum"
    frame, stamps, T = read_trajectory_tum(tmp_path / "trajectory.tum")
    assert frame is not None and frame.kind == "enu"
    assert abs(frame.datum.lat_deg - DATUM.lat_deg) < 1e-3  # first fix near the datum
    assert len(stamps) > 100
    csv = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert csv[0].startswith("# map_frame: kind=enu")
    assert csv[2].startswith("stamp_ns,lat_deg,lon_deg,height_m,roll_deg")
    lat = float(csv[3].split(",")[1])
    assert abs(lat - DATUM.lat_deg) < 1e-3


def test_bad_inputs_rejected_with_reasons():
    def bad(ctx, t_log, kind):
        if kind != "fix" or bad.done:
            return
        if t_log > gs.T0_NS + int(6e9):
            bad.done = True
            ctx.inject("/gnss/fix", "sensor_msgs/msg/NavSatFix",
                       _fix(t_log, np.nan, 11.58, 520.0, 0.01), t_log)
            ctx.inject("/gnss/fix", "sensor_msgs/msg/NavSatFix",
                       _fix(t_log + 1000, 48.1, 11.58, 520.0, 0.01, status=-1), t_log)
            # (a distinct stamp: the runtime rejects a repeated (frame, stamp) as
            # duplicate_stamp before the node sees it)
            ctx.inject("/imu/data", "sensor_msgs/msg/Imu",
                       _imu(t_log - int(1e9), [0, 0, 9.8], [0, 0, 0]), t_log)
            ctx.inject("/imu/data", "sensor_msgs/msg/Imu",
                       _imu(t_log + 1000, [np.nan, 0, 9.8], [0, 0, 0]), t_log)
            broken = msgs.PointCloud2(header=msgs.make_header(t_log, "lidar"), height=1,
                                      width=10, fields=[], is_bigendian=False, point_step=12,
                                      row_step=120, data=np.zeros(12, np.uint8),
                                      is_dense=True)
            ctx.inject("/points", "sensor_msgs/msg/PointCloud2", broken, t_log)
    bad.done = False
    node, ctx, out, _, _ = _run(bad=bad, drive=_Drive(duration=9.0))
    rej = node.inputs.as_dict()
    assert rej["gnss/fix"]["rejected_by_reason"].get("non_finite") == 1
    assert rej["gnss/fix"]["rejected_by_reason"].get("no_fix") == 1
    assert rej["imu/data"]["rejected_by_reason"].get("time_backwards") == 1
    assert rej["imu/data"]["rejected_by_reason"].get("non_finite") == 1
    assert sum(rej["points"]["rejected_by_reason"].values()) >= 1
    assert out  # the node kept working
    node.finalize(Path("/tmp") / "unused_georef_products_test")
    assert node.inputs.balanced()


def test_without_imu_clouds_are_rejected_not_stuck(tmp_path):
    drive = _Drive(duration=6.0)
    ctx = ReplayContext()
    node = GeoreferenceNode(context=ctx, parameter_overrides={"max_wait_s": 1.0})
    sy = drive.sy
    lat, lon, h = drive.frame.from_map(sy.fix_enu)
    for t_log, _, kind, i in drive.events():
        if kind == "fix":
            ctx.inject("/gnss/fix", "sensor_msgs/msg/NavSatFix",
                       _fix(sy.fix_t_ns[i], lat[i], lon[i], h[i], sy.fix_sigma), t_log)
        elif kind == "points":
            ctx.inject("/points", "sensor_msgs/msg/PointCloud2", drive.cloud(i)[0], t_log)
    ctx.spin_until(int(sy.imu_t_ns[-1]) + int(3e9))
    node.finalize(tmp_path)
    acc = node.inputs.as_dict()
    assert acc["points"]["used"] == 0
    assert acc["points"]["rejected_by_reason"].get("no_trajectory", 0) >= 1
    assert node.inputs.balanced()
    node.update_diagnostics()
    assert "not initialised" in str(node.diagnostics.as_dict())


def test_offline_smoothing_publishes_at_finalize(tmp_path):
    node, ctx, out, _, expected = _run(params={"offline_smoothing": True}, tf=False,
                                       drive=_Drive(duration=9.0))
    assert node.mounting_source == "config"
    assert not out  # nothing before the end of the run
    node.finalize(tmp_path)
    assert len(out) == len(expected)
    assert node.inputs.balanced()
    frame, _, _ = read_trajectory_tum(tmp_path / "trajectory.tum")
    assert "rts_smoothed" in (tmp_path / "trajectory.tum").read_text().splitlines()[1]
    errs = []
    for cloud in out:
        arr = pc2.read_points(cloud)
        got = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
        errs.append(frame.convert_to(LocalFrame(DATUM), got)
                    - expected[msgs.stamp_to_ns(cloud.header.stamp)])
    assert np.all(np.sqrt(np.mean(np.concatenate(errs) ** 2, axis=0)) < 0.05)


def test_utm_output_frame(tmp_path):
    node, ctx, out, odo, expected = _run(params={"map_projection": "utm"},
                                         drive=_Drive(duration=7.0))
    assert node.out_frame.epsg == 32632
    arr = pc2.read_points(out[-1])
    assert 600_000 < float(np.nanmean(arr["x"])) < 800_000  # UTM easting, float64 kept
    utm = node.out_frame
    got = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
    err = utm.convert_to(LocalFrame(DATUM), got) - expected[msgs.stamp_to_ns(out[-1].header.stamp)]
    assert np.all(np.sqrt(np.mean(err ** 2, axis=0)) < 0.05)


HUSKY = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "husky_gnss_imu_odom"


@pytest.mark.slow
@pytest.mark.skipif(not HUSKY.exists(), reason="real recording not available")
def test_real_husky_recording_runs_through_the_fusion(tmp_path):
    """Real NavSatFix 2.5 Hz / Imu 30 Hz (rotated mounting) / Odometry 10 Hz, 395 s."""
    from lidar_registration.io.bags import BagReader

    ctx = ReplayContext()
    node = GeoreferenceNode(context=ctx, parameter_overrides={
        # the IMU was mounted rotated +90 deg about x, then -90 deg about z (robot_localization)
        "fusion.imu_rotation_rpy_deg": [90.0, 0.0, -90.0],
        "fusion.accel_noise": 0.02, "fusion.gyro_noise": 0.004,
        "fusion.init_gyro_bias_sigma": 0.01, "fusion.init_accel_bias_sigma": 0.1,
        "fusion.accel_bias_rw": 1e-3, "fusion.gyro_bias_rw": 1e-4,
        "fusion.odometry_mode": "always"})
    ctx.play(BagReader(HUSKY).messages())
    products = node.finalize(tmp_path)
    acc = node.inputs.as_dict()
    assert node.inputs.balanced()
    assert acc["imu/data"]["used"] == 11865
    for topic in ("gnss/fix", "imu/data", "odom"):
        assert "exception" not in acc[topic]["rejected_by_reason"]
    s = node.summary()
    assert s["initialised"] and s["init"]["yaw_source"] == "gnss_track"
    # innovations consistent with the receiver's own sigma (0.9 m horizontal, 1.8 m up)
    rms = s["fix_innovation_rms_m"]
    assert rms["east"] < 2.0 and rms["north"] < 2.0 and rms["up"] < 4.0
    assert acc["gnss/fix"]["used"] >= 0.95 * acc["gnss/fix"]["received"]
    assert products["trajectory_csv"] == "trajectory.csv"


def test_offline_spool_on_disk_equals_in_memory(tmp_path):
    # spool_memory_mb 0: every cloud goes to .npy files; the output must not change
    outs = []
    for mb in (1024.0, 0.0):
        node, ctx, out, _, expected = _run(params={"offline_smoothing": True,
                                                   "spool_memory_mb": mb}, tf=False,
                                           drive=_Drive(duration=6.0))
        if mb == 0.0:
            assert node._spool_dir is not None and any(node._spool_dir.iterdir())
        node.finalize(tmp_path / str(mb))
        assert node._spool_dir is None and node.inputs.balanced()
        assert len(out) == len(expected)
        outs.append({msgs.stamp_to_ns(c.header.stamp): pc2.read_points(c) for c in out})
    assert outs[0].keys() == outs[1].keys()
    for k, arr in outs[0].items():
        np.testing.assert_array_equal(arr, outs[1][k])


@pytest.mark.parametrize("floor", [True, False])
def test_smoothed_messages_batched_equal_per_message(tmp_path, floor):
    """The smoothed odometry is built from whole-trajectory batches (floored covariances,
    R^T v, quaternions): every published message carries what the per-message code gives
    (docs/GEOREFERENCE.md, Speed), bit for bit."""
    node, ctx, out, odo, _ = _run(params={"offline_smoothing": True,
                                          "fix_covariance_floor": floor},
                                  tf=False, drive=_Drive(duration=7.0))
    node.finalize(tmp_path)
    nav = node.fusion.smooth()  # deterministic: the trajectory finalize published
    assert node.fusion.last_fix_cov is not None and len(odo) > 20
    index = {int(t): i for i, t in enumerate(nav.stamps_ns)}
    floored = node._floor_covariances(nav.cov_pose)
    for msg in odo:
        i = index[msgs.stamp_to_ns(msg.header.stamp)]
        R = nav.R_map_base[i]
        cov = node._floor_covariance(nav.cov_pose[i])
        assert np.array_equal(floored[i], cov)
        assert np.array_equal(np.asarray(msg.pose.covariance).reshape(6, 6), cov)
        lin = R.T @ nav.velocities[i]
        t = msg.twist.twist.linear
        assert [t.x, t.y, t.z] == [float(v) for v in lin]
        q = Rotation.from_matrix(R).as_quat()
        o = msg.pose.pose.orientation
        assert [o.x, o.y, o.z, o.w] == [float(v) for v in q]
        p = msg.pose.pose.position
        assert [p.x, p.y, p.z] == [float(v) for v in nav.positions[i]]
    # the sigma-only form (no full covariance) is floored the same way
    sig = nav.sigmas[:50]
    per = np.array([node._floor_covariance(np.diag(s ** 2)) for s in sig])
    i6 = np.arange(6)
    diag = np.zeros((len(sig), 6, 6))
    diag[:, i6, i6] = sig ** 2
    assert np.array_equal(node._floor_covariances(diag), per)


def test_immutable_cloud_buffers_are_kept_without_a_copy(tmp_path):
    """A cloud whose data is a read-only view of ``bytes`` (what the replay gives) is kept
    as that view (no copy, docs/GEOREFERENCE.md, Speed); anything writable is copied. The
    published clouds are the same bytes either way."""
    from lidar_registration.nodes.georeference import _immutable_buffer

    raw = bytes(range(256)) * 4
    assert _immutable_buffer(np.frombuffer(raw, np.uint8)[8:])
    assert _immutable_buffer(np.frombuffer(memoryview(raw), np.uint8))
    assert not _immutable_buffer(np.frombuffer(bytearray(raw), np.uint8))
    own = np.zeros(10)
    ro = own[2:]
    ro.setflags(write=False)
    assert not _immutable_buffer(own) and not _immutable_buffer(ro)

    class _BytesDrive(_Drive):
        def cloud(self, header_ns, n=1500):
            cloud, p_map = super().cloud(header_ns, n)
            again = msgs.deserialize(msgs.serialize(cloud), "sensor_msgs/msg/PointCloud2")
            assert _immutable_buffer(pc2.read_points(again))
            return again, p_map

    outs = []
    for drive in (_Drive(duration=6.0, seed=4), _BytesDrive(duration=6.0, seed=4)):
        node, ctx, out, _, _ = _run(params={"offline_smoothing": True}, tf=False,
                                    drive=drive)
        if isinstance(drive, _BytesDrive):
            assert all(_immutable_buffer(item[1]) for item in node._spool)
        else:
            assert not any(_immutable_buffer(item[1]) for item in node._spool)
        node.finalize(tmp_path / str(len(outs)))
        outs.append([msgs.serialize(c) for c in out])
    assert len(outs[0]) > 3 and outs[0] == outs[1]
