"""motion_correction and temporal_fusion nodes on the replay backend, synthetic drives."""

import pathlib

import numpy as np
import pytest

from lidar_registration import motion_synthetic as ms
from lidar_registration import msgs, se3
from lidar_registration.msgs import convert
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.nodes.motion_correction import MotionCorrectionNode
from lidar_registration.nodes.temporal_fusion import TemporalFusionNode
from lidar_registration.runtime import Node, QoS
from lidar_registration.runtime.replay import ReplayContext

T0 = 1_717_408_800_000_000_000
VELODYNE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                     "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                     "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
AUTOWARE = np.dtype({"names": ["x", "y", "z", "intensity", "channel", "time_stamp"],
                     "formats": ["<f4", "<f4", "<f4", "u1", "<u2", "<u4"],
                     "offsets": [0, 4, 8, 12, 14, 16], "itemsize": 32})
NO_TIME = np.dtype({"names": ["x", "y", "z", "intensity"],
                    "formats": ["<f4", "<f4", "<f4", "<f4"]})


def _imu_msg(stamp, w):
    z = np.zeros(9)
    return msgs.Imu(header=msgs.make_header(int(stamp), "base_link"),
                    orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=z, angular_velocity=convert.vector3(w),
                    angular_velocity_covariance=z,
                    linear_acceleration=convert.vector3(np.zeros(3)),
                    linear_acceleration_covariance=z)


def _cloud(pts, stamps, header_ns, layout):
    arr = np.zeros(len(pts), layout)
    arr["x"], arr["y"], arr["z"] = pts.T.astype(np.float32)
    if "time" in layout.names:
        arr["time"] = ((stamps - header_ns) * 1e-9).astype(np.float32)
    if "time_stamp" in layout.names:
        arr["time_stamp"] = (stamps - header_ns).astype(np.uint32)
    return pc2.create_cloud_from_array(msgs.make_header(header_ns, "lidar"), arr)


class _Run:
    """A replay with the two nodes and a probe collecting their outputs."""

    def __init__(self, motion_params=None, fusion_params=None, with_fusion=True):
        self.ctx = ReplayContext()
        self.motion = MotionCorrectionNode(context=self.ctx,
                                           parameter_overrides=motion_params or {})
        self.fusion = TemporalFusionNode(context=self.ctx,
                                         parameter_overrides=fusion_params or {}) \
            if with_fusion else None
        probe = Node("probe", context=self.ctx)
        self.deskewed, self.fused = [], []
        probe.create_subscription("sensor_msgs/msg/PointCloud2", "/points/deskewed",
                                  self.deskewed.append, QoS.default())
        probe.create_subscription("sensor_msgs/msg/PointCloud2", "/points/fused",
                                  self.fused.append, QoS.default())

    def inject(self, events):
        for t, topic, typename, msg in sorted(events, key=lambda e: e[0]):
            self.ctx.inject(topic, typename, msg, int(t))


def _drive_events(drive, scene, n_scans, layout=VELODYNE, imu=True, odom=True,
                  header_at="start", rng=None):
    rng = rng or np.random.default_rng(0)
    ev = []
    tf = convert.make_tf_message([convert.make_transform_stamped(drive.T_base_lidar,
                                                                 "base_link", "lidar", T0)])
    ev.append((T0, "/tf_static", "tf2_msgs/msg/TFMessage", tf))
    end = T0 + 1_000_000_000 + (n_scans + 1) * 100_000_000
    if imu:
        for s, w in zip(*drive.imu(T0, end), strict=True):
            ev.append((s + 500_000, "/imu/data", "sensor_msgs/msg/Imu", _imu_msg(s, w)))
    if odom:
        for s, T, v in zip(*drive.odometry(T0, end), strict=True):
            ev.append((s + 2_000_000, "/odom", "nav_msgs/msg/Odometry",
                       convert.make_odometry(T, int(s), "odom", "base_link", twist_linear=v)))
    scans = []
    for k in range(n_scans):
        start = T0 + 1_000_000_000 + k * 100_000_000
        pts, st = drive.sweep(scene, start, rng)
        header = start if header_at == "start" else start + 100_000_000
        ev.append((start + 103_000_000, "/points", "sensor_msgs/msg/PointCloud2",
                   _cloud(pts, st, header, layout)))
        scans.append((pts, st, header))
    return ev, scans


@pytest.fixture(scope="module")
def scene():
    return ms.make_scene(np.random.default_rng(3), 9000)


@pytest.fixture(scope="module")
def drive():
    return ms.SyntheticDrive(v_base=np.array([15.0, 0.2, 0.0]),
                             w_base=np.radians([1.0, -1.0, 30.0]),
                             T_base_lidar=ms.make_T_base_lidar(), t0_ns=T0)


def _xyz(cloud):
    arr = pc2.read_points(cloud)
    return np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(float), arr


def test_deskew_node_velodyne_layout_end_to_end(scene, drive):
    run = _Run()
    ev, scans = _drive_events(drive, scene, 8)
    run.inject(ev)
    assert len(run.deskewed) == 8
    for cloud, (pts, st, _header) in zip(run.deskewed, scans, strict=True):
        xyz, arr = _xyz(cloud)
        assert arr.dtype == VELODYNE and len(arr) == len(pts)    # same fields, order, count
        target = msgs.stamp_to_ns(cloud.header.stamp)
        assert abs(target - st.max()) < 200     # target_time: end (float32 s field: ~ns)
        times = pc2.point_stamps_ns(cloud, arr)
        np.testing.assert_allclose(times.stamps_ns - st, 0, atol=200)  # times kept
        truth = drive.truth_at(pts, st, target)
        assert np.sqrt(np.mean(np.sum((xyz - truth) ** 2, 1))) < 2e-3
    assert run.motion.summary()["motion_sources"] == {"imu+odom_pose": 8}
    assert run.motion.summary()["time_sources"] == {"field:time": 8}
    acc = run.motion.inputs.as_dict()
    assert acc["points"]["used"] == 8 and acc["points"]["rejected"] == 0
    assert run.motion.inputs.balanced()
    # fusion: 6 frames, every fused point in the newest frame on the world geometry
    assert len(run.fused) == 8
    last = run.fused[-1]
    xyz, arr = _xyz(last)
    assert set(np.unique(arr["age"])) == set(range(6))
    T_wl = drive.T_world_lidar(np.array([msgs.stamp_to_ns(last.header.stamp)]))[0]
    world = se3.apply_T(T_wl, xyz)
    truth_world = []
    for age in range(6):
        pts, st, _ = scans[7 - age]
        Tk = drive.T_world_lidar(st)
        truth_world.append(np.einsum("nij,nj->ni", Tk[:, :3, :3], pts) + Tk[:, :3, 3])
    err = world - np.vstack(truth_world)
    assert np.sqrt(np.mean(np.sum(err ** 2, 1))) < 3e-3
    assert run.fusion.inputs.balanced()


def test_deskew_node_autoware_uint32_times_become_signed(scene, drive):
    run = _Run(with_fusion=False)
    ev, scans = _drive_events(drive, scene, 3, layout=AUTOWARE)
    run.inject(ev)
    assert len(run.deskewed) == 3
    cloud = run.deskewed[-1]
    xyz, arr = _xyz(cloud)
    assert arr.dtype.names == AUTOWARE.names and arr.dtype.itemsize == 32
    assert arr.dtype.fields["time_stamp"][0] == np.dtype("<i4")
    times = pc2.point_stamps_ns(cloud, arr)
    np.testing.assert_array_equal(times.stamps_ns, scans[-1][1])


def test_deskew_node_without_time_field_appends_time(scene, drive):
    run = _Run(with_fusion=False)
    ev, scans = _drive_events(drive, scene, 3, layout=NO_TIME)
    run.inject(ev)
    assert len(run.deskewed) == 3
    xyz, arr = _xyz(run.deskewed[-1])
    assert arr.dtype.names == ("x", "y", "z", "intensity", "time")
    assert run.motion.summary()["time_sources"] == {"azimuth": 3}
    pts, st, _ = scans[-1]
    derived = pc2.point_stamps_ns(run.deskewed[-1], arr).stamps_ns
    good = np.abs(derived - st) < 20_000          # all but the seam points
    assert good.mean() > 0.99
    truth = drive.truth_at(pts[good], st[good], msgs.stamp_to_ns(run.deskewed[-1].header.stamp))
    assert np.sqrt(np.mean(np.sum((xyz[good] - truth) ** 2, 1))) < 3e-3


def test_deskew_node_constant_velocity_fallback_is_announced(scene):
    slow = ms.SyntheticDrive(v_base=np.array([8.0, 0, 0]), w_base=np.radians([0, 0, 15.0]),
                             T_base_lidar=np.eye(4), t0_ns=T0)
    run = _Run(with_fusion=False)
    ev, _ = _drive_events(slow, scene, 4, imu=False, odom=False)
    run.inject(ev)
    assert len(run.deskewed) == 4
    sources = run.motion.summary()["motion_sources"]
    assert sources.get("constant_velocity", 0) >= 3
    diag = run.motion.diagnostics.as_dict()
    assert diag["level"] == "WARN" and "constant-velocity" in diag["message"]
    assert diag["values"]["motion_source"] == "constant_velocity"


def test_deskew_node_rejects_bad_clouds_with_reasons(drive):
    run = _Run(with_fusion=False)
    good = _cloud(np.ones((10, 3)), T0 + np.arange(10), T0, VELODYNE)
    bad = msgs.PointCloud2(header=good.header, height=1, width=20, fields=good.fields,
                           is_bigendian=False, point_step=22, row_step=440,
                           data=good.data, is_dense=True)
    run.ctx.inject("/points", "sensor_msgs/msg/PointCloud2", bad, T0)
    long_pts = np.ones((10, 3))
    # its own stamp: a second cloud stamped T0 would be rejected as a duplicate first
    long = _cloud(long_pts, T0 + np.arange(10) * 100_000_000, T0 + 1_000_000, VELODYNE)
    run.ctx.inject("/points", "sensor_msgs/msg/PointCloud2", long, T0 + 1)
    acc = run.motion.inputs.as_dict()["points"]
    assert acc["rejected"] == 2
    assert set(acc["rejected_by_reason"]) == {"truncated_data", "sweep_too_long"}
    assert len(run.deskewed) == 0


def test_fusion_node_gap_resets_window(scene, drive):
    run = _Run(fusion_params={"window_size": 4})
    ev, _ = _drive_events(drive, scene, 9)
    clouds = [e for e in ev if e[1] == "/points"]
    drop = {clouds[5][0], clouds[6][0], clouds[7][0]}
    run.inject([e for e in ev if e[0] not in drop or e[1] != "/points"])
    assert len(run.fused) == 6
    ages = [int(pc2.read_points(c)["age"].max()) + 1 for c in run.fused]
    assert ages == [1, 2, 3, 4, 4, 1]
    assert run.fusion.summary()["resets"] == {"gap": 1}


DATA = pathlib.Path(__file__).resolve().parents[3] / "shared" / "data"


@pytest.mark.parametrize("folder,topic,field,period_s", [
    ("vlp16_velodyne_driver_layout", "/velodyne_points", "time", 0.1),
    ("vlp32_autoware_layout", "/sensing/lidar/front/pointcloud_raw_ex", "time_stamp", 0.05),
])
def test_deskew_node_on_real_driver_layouts(folder, topic, field, period_s):
    from lidar_registration.io.bags import BagReader

    if not (DATA / folder).exists():
        pytest.skip("real recordings not present")
    run = _Run(with_fusion=False)
    reader = BagReader(DATA / folder)
    run.ctx.play(reader.messages(topics=[topic]), remap={topic: "/points"})
    n = reader.topics()[topic].count
    summary = run.motion.summary()
    assert summary["time_sources"] == {f"field:{field}": n}
    # the node derives one revolution per cloud from the driver's time field
    assert summary["sweep_span_s_median"] == pytest.approx(period_s, rel=0.05)
    assert len(run.deskewed) == n and run.motion.inputs.balanced()
    out = run.deskewed[-1]
    arr = pc2.read_points(out)
    assert arr.dtype.names == tuple(f.name for f in reader_first_fields(reader, topic))
    times = pc2.point_stamps_ns(out, arr)
    span = (times.stamps_ns.max() - times.stamps_ns.min()) * 1e-9
    assert span == pytest.approx(period_s, rel=0.05)         # times survive the rewrite


def reader_first_fields(reader, topic):
    for bm in reader.messages(topics=[topic]):
        return bm.message().fields
    return []


def test_odometry_callbacks_store_what_pose_to_matrix_gives(drive):
    """The nodes keep an Odometry message's quaternion and make its rotation later, in a
    batch: the stored samples are bit for bit those of the 4x4 route (pose_to_matrix, then
    add_odometry / PoseBuffer.add), and bad messages are rejected with the same reasons."""
    from lidar_registration.fusion import PoseBuffer
    from lidar_registration.motion import EgoMotion, MotionCorrectionConfig

    run = _Run()
    ref_ego = EgoMotion(MotionCorrectionConfig())
    ref_poses = PoseBuffer(5.0, 0.05, 1.0)
    events = []
    st, T, v = drive.odometry(T0, T0 + 600_000_000)
    for k, (s, Tk, vk) in enumerate(zip(st, T, v, strict=True)):
        msg = convert.make_odometry(Tk, int(s), "odom", "base_link", twist_linear=vk,
                                    twist_angular=np.radians([0.1, -0.3, 30.0]))
        if k % 4 == 1:                        # a non-unit quaternion of the same rotation
            o = msg.pose.pose.orientation
            o.x, o.y, o.z, o.w = -2.5 * o.x, -2.5 * o.y, -2.5 * o.z, -2.5 * o.w
        events.append((int(s), "/odom", "nav_msgs/msg/Odometry", msg))
        T_msg = convert.pose_to_matrix(msg.pose.pose)
        tw = msg.twist.twist
        ref_ego.add_odometry(int(s), T_msg, np.array([tw.linear.x, tw.linear.y, tw.linear.z]),
                             np.array([tw.angular.x, tw.angular.y, tw.angular.z]))
        ref_poses.add(int(s), T_msg)
    bad_q = convert.make_odometry(T[0], int(st[-1]) + 10**7, "odom", "base_link")
    o = bad_q.pose.pose.orientation
    o.x = o.y = o.z = o.w = 0.0
    bad_p = convert.make_odometry(T[0], int(st[-1]) + 2 * 10**7, "odom", "base_link")
    bad_p.pose.pose.position.x = float("nan")
    events += [(int(st[-1]) + 10**7, "/odom", "nav_msgs/msg/Odometry", bad_q),
               (int(st[-1]) + 2 * 10**7, "/odom", "nav_msgs/msg/Odometry", bad_p)]
    run.inject(events)
    s_a, rows_a = ref_ego._odom_window(0, 2**62)
    s_b, rows_b = run.motion.corrector.ego._odom_window(0, 2**62)
    assert np.array_equal(s_a, s_b) and np.array_equal(rows_a, rows_b)
    for q in np.linspace(st[0], st[-1] + 40_000_000, 57).astype(np.int64):
        ref = ref_poses.pose_at(int(q))
        got = run.fusion.poses.pose_at(int(q))
        assert (ref is None and got is None) or np.array_equal(got, ref)
    for node in (run.motion, run.fusion):
        acc = node.inputs.as_dict()["odom"]
        assert acc["used"] == len(st) and acc["rejected"] == 2
        assert acc["rejected_by_reason"] == {"bad_quaternion": 1, "non_finite": 1}
