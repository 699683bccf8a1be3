"""obstacle_detection node on the replay backend: topics, markers, tracking frame, products."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.msgs.convert import make_tf_message, make_transform_stamped
from lidar_registration.msgs.pointcloud2 import create_cloud_from_array, read_points
from lidar_registration.nodes.obstacle_detection import ObstacleDetectionNode
from lidar_registration.obstacle_scenes import Box, Scene
from lidar_registration.runtime import Node, QoS
from lidar_registration.runtime.replay import ReplayContext

T0 = 1_700_000_000_000_000_000
DT = 100_000_000
OUTPUTS = {"points/ground": "sensor_msgs/msg/PointCloud2",
           "points/obstacles": "sensor_msgs/msg/PointCloud2",
           "obstacles/markers": "visualization_msgs/msg/MarkerArray",
           "obstacles/grid": "nav_msgs/msg/OccupancyGrid"}
PARAMS = {"mode": "360", "ground.sensor_height_m": 1.8}


def _graph(params=None):
    ctx = ReplayContext()
    node = ObstacleDetectionNode(context=ctx, parameter_overrides={**PARAMS, **(params or {})})
    got: dict[str, list] = {k: [] for k in OUTPUTS}
    listener = Node("listener", context=ctx)
    for topic, typename in OUTPUTS.items():
        listener.create_subscription(typename, topic, got[topic].append, QoS.default())
    return ctx, node, got


def _cloud(points, stamp_ns, age=None, frame="lidar"):
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    if age is not None:
        dt.append(("age", "u1"))
    arr = np.zeros(len(points), dtype=dt)
    arr["x"], arr["y"], arr["z"] = points.T
    if age is not None:
        arr["age"] = age
    return create_cloud_from_array(msgs.make_header(stamp_ns, frame), arr)


def _scan(i, car_x0=10.0, car_v=1.0, ego_step=0.0):
    """Frame i as seen from a vehicle that advanced ego_step*i: a car moving car_v m/frame
    in the world and a static pedestrian at x=20 (world)."""
    ego = ego_step * i
    scene = Scene(boxes=[Box(car_x0 + car_v * i - ego, 0.0, 4.5, 1.8, 1.5, label=1000),
                         Box(20.0 - ego, -5.0, 0.6, 0.6, 1.8, label=1001)])
    return scene.scan("vlp16", noise_m=0.01, seed=i).points


def _feed(ctx, n, tf=False, **kw):
    for i in range(n):
        stamp = T0 + i * DT
        if tf:  # vehicle moving along x at ego_step per frame, lidar frame = map axes
            for t in (stamp, stamp + DT // 2):
                T = np.eye(4)
                T[0, 3] = kw.get("ego_step", 0.0) * (t - T0) / DT
                ctx.inject("/tf", "tf2_msgs/msg/TFMessage",
                           make_tf_message([make_transform_stamped(T, "map", "lidar", t)]), t)
        ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2", _cloud(_scan(i, **kw), stamp),
                   stamp + DT // 2)


def test_outputs_and_markers():
    ctx, node, got = _graph()
    _feed(ctx, 6)
    assert all(len(v) == 6 for v in got.values())
    # obstacles cloud: a cluster and a track id per point, both objects present
    obs = read_points(got["points/obstacles"][-1])
    assert {"cluster", "track_id"} <= set(obs.dtype.names)
    assert len(np.unique(obs["cluster"])) == 2 and (obs["track_id"] > 0).all()
    ground = read_points(got["points/ground"][-1])
    assert len(ground) > 1000 and np.all(ground["z"] < -1.5)
    # grid: square cells at the gcd of 0.6 x 0.4 m, labels from the documented set
    grid = got["obstacles/grid"][-1]
    assert grid.info.resolution == pytest.approx(0.2)
    assert set(np.unique(grid.data)) <= {-1, 0, 50, 100} and (grid.data == 100).sum() >= 6
    assert grid.info.width * grid.info.height == len(grid.data)
    # markers: a box, an id text and (confirmed tracks) a velocity arrow per object
    mk = got["obstacles/markers"][-1].markers
    M = msgs.get_type("visualization_msgs/msg/Marker")
    boxes = [m for m in mk if m.ns == "boxes" and m.action == M.ADD]
    texts = [m for m in mk if m.ns == "ids" and m.action == M.ADD]
    arrows = [m for m in mk if m.ns == "velocity" and m.action == M.ADD]
    assert len(boxes) == 2 and len(texts) == 2 and len(arrows) == 2
    assert {m.text for m in texts} == {str(m.id) for m in boxes}
    for m in mk:
        msgs.serialize(m, "visualization_msgs/msg/Marker")
    # the moving car's arrow points forward, about 10 m/s (1 m per 0.1 s frame)
    car = min(arrows, key=lambda m: abs(m.points[0].y))
    assert car.points[1].x - car.points[0].x == pytest.approx(10.0, abs=1.5)
    assert node.inputs.balanced()


def test_stale_ids_get_delete_markers():
    ctx, node, got = _graph()
    _feed(ctx, 4)
    ids_before = {m.id for m in got["obstacles/markers"][-1].markers if m.ns == "boxes"}
    # the objects vanish: an all-ground cloud
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
               _cloud(Scene().scan("vlp16").points, T0 + 4 * DT), T0 + 4 * DT + 1)
    last = got["obstacles/markers"][-1].markers
    M = msgs.get_type("visualization_msgs/msg/Marker")
    deleted = {m.id for m in last if m.action == M.DELETE and m.ns == "boxes"}
    assert deleted == ids_before
    assert not [m for m in last if m.action == M.ADD]


def test_age_field_scales_density_threshold(tmp_path):
    ctx, node, _ = _graph()
    pts = np.vstack([_scan(0, car_v=0.0) for _ in range(2)])
    age = np.repeat([0, 5], len(pts) // 2)
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2", _cloud(pts, T0, age=age), T0)
    node.finalize(tmp_path)
    rec = json.loads((tmp_path / "obstacles.json").read_text())["frames"][0]
    assert rec["n_fused_frames"] == 6 and rec["density_threshold"] == 4


def test_tracking_in_map_with_tf_and_in_vehicle_frame_without():
    # the vehicle drives at 10 m/s, the car ahead at 10 m/s too, the pedestrian stands
    kw = {"car_x0": 12.0, "car_v": 1.0, "ego_step": 1.0}
    ctx, node, _ = _graph()
    _feed(ctx, 8, tf=True, **kw)
    rec = node.records[-1]
    assert rec["tracking_frame"] == "map" and rec["tracking_fixed"]
    tracks = [t for t in rec["tracks"] if t["confirmed"]]
    ped = min(tracks, key=lambda t: abs(t["position"][1] + 5.0))
    car = min(tracks, key=lambda t: abs(t["position"][1]))
    assert np.hypot(*ped["velocity"]) < 1.0
    assert car["velocity"][0] == pytest.approx(10.0, abs=1.5)
    # no ego pose: vehicle frame, relative velocities (the standing pedestrian comes closer)
    ctx2, node2, _ = _graph()
    _feed(ctx2, 8, tf=False, **kw)
    rec2 = node2.records[-1]
    assert rec2["tracking_frame"] == "lidar" and not rec2["tracking_fixed"]
    ped2 = min((t for t in rec2["tracks"] if t["confirmed"]),
               key=lambda t: abs(t["position"][1] + 5.0))
    assert ped2["velocity"][0] == pytest.approx(-10.0, abs=1.5)


def test_bad_clouds_rejected_with_reason():
    ctx, node, got = _graph()
    good = _cloud(_scan(0), T0)
    bad = msgs.PointCloud2(header=good.header, height=1, width=good.width + 10,
                           fields=good.fields, is_bigendian=False, point_step=good.point_step,
                           row_step=good.point_step * (good.width + 10), data=good.data,
                           is_dense=True)
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2", bad, T0)
    arr = np.zeros(10, dtype=[("a", "<f4"), ("b", "<f4")])
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
               create_cloud_from_array(msgs.make_header(T0 + DT, "lidar"), arr), T0 + DT)
    nan = _scan(0)
    nan[::3] = np.nan
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2", _cloud(nan, T0 + 2 * DT),
               T0 + 2 * DT)
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
               _cloud(np.zeros((0, 3)), T0 + 3 * DT), T0 + 3 * DT)
    acc = node.inputs.as_dict()["points/fused"]
    assert acc["received"] == 4 and acc["used"] == 2 and acc["rejected"] == 2
    assert set(acc["rejected_by_reason"]) <= {"truncated_data", "bad_row_step", "no_xyz",
                                              "size_overflow"}
    assert "no_xyz" in acc["rejected_by_reason"]
    assert len(got["points/obstacles"]) == 2
    assert len(node.records[0]["detections"]) == 2        # the NaN cloud still has both
    assert node.records[1]["detections"] == []            # the empty cloud has none


def test_finalize_writes_obstacles_json(tmp_path):
    ctx, node, _ = _graph()
    _feed(ctx, 3)
    products = node.finalize(tmp_path)
    assert products == {"obstacles": "obstacles.json"}
    doc = json.loads((tmp_path / "obstacles.json").read_text())
    assert len(doc["frames"]) == 3 and doc["grid"]["mode"] == "360"
    d = doc["frames"][-1]["detections"]
    assert len(d) == 2 and {"center", "size_lwh", "yaw_rad", "track_id"} <= set(d[0])


def test_ground_prior_from_tf_base_height(tmp_path):
    ctx, node, _ = _graph({"base_height_m": 0.6, "ground.estimate_sensor_height": False})
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.0, 1.2]
    ctx.inject("/tf_static", "tf2_msgs/msg/TFMessage",
               make_tf_message([make_transform_stamped(T, "base_link", "lidar", T0)]), T0)
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2", _cloud(_scan(0), T0), T0 + 1)
    assert node.records[-1]["sensor_height_m"] == pytest.approx(1.8, abs=1e-6)
    assert len(node.records[-1]["detections"]) == 2


def test_tracking_in_odom_from_the_odom_topic():
    from lidar_registration.msgs.convert import make_odometry

    ctx, node, _ = _graph()
    ctx.inject("/tf_static", "tf2_msgs/msg/TFMessage",
               make_tf_message([make_transform_stamped(np.eye(4), "base_link", "lidar", T0)]),
               T0)
    for i in range(8):
        stamp = T0 + i * DT
        for t in (stamp - DT // 4, stamp + DT // 4):   # 40 Hz odometry around each cloud
            T = np.eye(4)
            T[0, 3] = 1.0 * (t - T0) / DT
            ctx.inject("/odom", "nav_msgs/msg/Odometry",
                       make_odometry(T, t, "odom", "base_link"), t)
        ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
                   _cloud(_scan(i, car_x0=12.0, car_v=1.0, ego_step=1.0), stamp), stamp + DT // 4)
    rec = node.records[-1]
    assert rec["tracking_frame"] == "odom" and rec["tracking_fixed"]
    tracks = [t for t in rec["tracks"] if t["confirmed"]]
    ped = min(tracks, key=lambda t: abs(t["position"][1] + 5.0))
    car = min(tracks, key=lambda t: abs(t["position"][1]))
    assert np.hypot(*ped["velocity"]) < 1.0
    assert car["velocity"][0] == pytest.approx(10.0, abs=1.5)
    assert node.inputs.balanced()


@pytest.mark.parametrize("big", [False, True])
def test_fused_layout_read_from_the_buffer(big):
    """A fused cloud's 23-byte layout (x, y, z, intensity float32, ring uint16, time float32,
    age uint8), little- or big-endian: the node reads its columns from the buffer and gives
    the same records and ground/obstacle points as the detector on the generic copy."""
    from lidar_registration.obstacle_output import subset_cloud
    from lidar_registration.obstacles import detect_obstacles

    scans = [Scene(boxes=[Box(10.0 + 0.3 * i, 0.0, 4.5, 1.8, 1.5, label=1000)]).scan(
        "vlp16", noise_m=0.01, seed=i) for i in range(3)]
    o = ">" if big else "<"
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time", "age"],
                   "formats": [o + "f4", o + "f4", o + "f4", o + "f4", o + "u2", o + "f4", "u1"],
                   "offsets": [0, 4, 8, 12, 16, 18, 22], "itemsize": 23})
    n = sum(len(s.points) for s in scans)
    arr = np.zeros(n, dtype=dt)
    pts = np.vstack([s.points for s in scans])
    arr["x"], arr["y"], arr["z"] = pts.T
    arr["ring"] = np.concatenate([s.ring for s in scans])
    arr["age"] = np.repeat([2, 1, 0], [len(s.points) for s in scans])
    arr["x"][::50] = np.nan
    ctx, node, got = _graph()
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
               create_cloud_from_array(msgs.make_header(T0, "lidar"), arr), T0)
    rec = node.records[-1]
    assert rec["n_fused_frames"] == 3 and rec["detections"]
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    det = detect_obstacles(xyz, node.config, n_frames=3, sensor_height_m=1.8,
                           point_age=np.array(arr["age"]), point_ring=np.array(arr["ring"]))
    assert rec["n_ground"] == det.ground.n_ground
    assert len(rec["detections"]) == det.n_objects
    ground = got["points/ground"][-1]
    want = subset_cloud(ground.header, arr, det.ground.is_ground, is_dense=True)
    assert msgs.serialize(ground) == msgs.serialize(want)
    obst = read_points(got["points/obstacles"][-1])
    in_obj = det.point_cluster >= 0
    assert np.array_equal(obst["x"], xyz[in_obj, 0])
    assert np.array_equal(obst["cluster"], det.point_cluster[in_obj])


def test_sub_array_age_field_is_no_per_point_age():
    """An ``age`` field with count 2 is not a per-point age: the cloud is processed as one
    frame (it used to raise in the boolean mask of the frame count)."""
    pts = _scan(0)
    arr = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("age", "u1", (2,))])
    arr["x"], arr["y"], arr["z"] = pts.T
    arr["age"] = 3
    ctx, node, got = _graph()
    ctx.inject("/points/fused", "sensor_msgs/msg/PointCloud2",
               create_cloud_from_array(msgs.make_header(T0, "lidar"), arr), T0)
    assert node.records[-1]["n_fused_frames"] == 1
    assert got["points/ground"]
