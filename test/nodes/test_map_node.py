"""map_building node on the replay backend: synthetic georeferenced drive, outputs, products."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration import msgs
from lidar_registration.map_io import read_las
from lidar_registration.mapping_synthetic import cast_scan, mesh_to_scene, street_scene
from lidar_registration.msgs import convert
from lidar_registration.msgs import pointcloud2 as pc2
from lidar_registration.nodes.map_building import MapBuildingNode
from lidar_registration.runtime import Node, QoS
from lidar_registration.runtime.replay import ReplayContext
from lidar_registration.se3 import make_T

T0 = 1_717_408_800_000_000_000
SCAN_NS = 100_000_000
GEO = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t_abs", "<f8")])
COV = np.diag([0.5**2, 0.5**2, 0.5**2] + [np.deg2rad(0.1) ** 2] * 3)  # converged INS


@pytest.fixture(scope="module")
def scene():
    return mesh_to_scene(street_scene(length_m=80.0, seed=7))


def _truth(i):
    return make_T(Rotation.identity(), [10.0 + i, 0.3 * np.sin(i / 5.0), 1.8])


def _geo_cloud(pts_map, stamp):
    arr = np.zeros(len(pts_map), GEO)
    arr["x"], arr["y"], arr["z"] = pts_map.T.astype(np.float32)
    arr["t_abs"] = stamp * 1e-9
    return pc2.create_cloud_from_array(msgs.make_header(stamp, "map"), arr)


def _run(scene, n, params, tmp_path=None, offset=(0.2, -0.1, 0.0)):
    ctx = ReplayContext()
    node = MapBuildingNode(context=ctx, parameter_overrides=params)
    probe = Node("probe", context=ctx)
    got = {"odom": [], "path": [], "diag": []}
    probe.create_subscription("nav_msgs/msg/Odometry", "/odometry/mapped", got["odom"].append,
                              QoS.default())
    probe.create_subscription("nav_msgs/msg/Path", "/map/path", got["path"].append,
                              QoS.default())
    probe.create_subscription("diagnostic_msgs/msg/DiagnosticArray", "/diagnostics",
                              got["diag"].append, QoS.default())
    rng = np.random.default_rng(0)
    for i in range(n):
        stamp = T0 + i * SCAN_NS
        T = _truth(i)
        Tn = T.copy()
        Tn[:3, 3] += offset  # a constant georeferencing error: the map stays consistent
        odo = convert.make_odometry(Tn, stamp, "map", "base_link", COV)
        ctx.inject("/odometry/georeferenced", "nav_msgs/msg/Odometry", odo, stamp)
        pts = cast_scan(scene, T, rng=rng) @ Tn[:3, :3].T + Tn[:3, 3]
        pts[::50] = np.nan  # invalid points are NaN in georeferenced clouds
        ctx.inject("/points/georeferenced", "sensor_msgs/msg/PointCloud2",
                   _geo_cloud(pts, stamp), stamp + 1_000_000)
    ctx.spin_until(T0 + n * SCAN_NS + 6_000_000_000)
    return ctx, node, probe, got


def test_node_maps_publishes_and_accounts(scene, tmp_path):
    n = 15
    ctx, node, probe, got = _run(scene, n, {"map_publish_period_s": 1.0,
                                            "datum_lat_deg": 48.1, "datum_lon_deg": 11.5,
                                            "datum_h_m": 500.0})
    assert len(got["odom"]) == n
    last = convert.pose_to_matrix(got["odom"][-1].pose.pose)
    # the mapped pose follows the georeferenced frame consistently (constant offset kept)
    expected = _truth(n - 1)[:3, 3] + [0.2, -0.1, 0.0]
    assert np.linalg.norm(last[:3, 3] - expected) < 0.1
    assert got["path"] and len(got["path"][-1].poses) >= n // 2  # keyframes every ~1 m
    acc = node.inputs.as_dict()
    assert "no_odometry" not in json.dumps(acc)
    # a late subscriber still gets the map (transient local)
    late = []
    probe.create_subscription("sensor_msgs/msg/PointCloud2", "/map", late.append,
                              QoS.transient_local())
    ctx.spin_until(T0 + (n + 100) * SCAN_NS)
    assert late, "transient-local map not delivered to a late subscriber"
    xyz, _ = pc2.read_xyz(late[-1])
    assert len(xyz) > 1000
    keys = set()
    for arr in got["diag"]:
        for st in arr.status:
            keys |= {kv.key for kv in st.values}
    assert {"icp_fitness", "inlier_rmse_m", "correction_m", "degenerate"} <= keys
    # save_map trigger writes the products; they read back with the CRS
    ctx.inject("/save_map", "std_msgs/msg/String", msgs.String(data=str(tmp_path / "saved")),
               T0 + (n + 101) * SCAN_NS)
    pts, crs, meta = read_las(tmp_path / "saved" / "map.las")
    assert len(pts) == node.mapper.map.n_points
    assert meta["origin"]["lat_deg"] == 48.1 and crs is not None
    products = node.finalize(tmp_path / "final")
    assert {"map_las", "map_ply", "map_pcd", "map_scans"} <= set(products)
    scans = json.loads((tmp_path / "final" / "map_scans.json").read_text())
    assert len(scans["scans"]) == n
    assert laspy.read(str(tmp_path / "final" / "map.las")).header.point_count == len(pts)


def test_bad_clouds_and_missing_odometry_are_rejected(scene):
    ctx = ReplayContext()
    node = MapBuildingNode(context=ctx, parameter_overrides={"max_wait_s": 0.2})
    bad = _geo_cloud(np.zeros((10, 3)), T0)
    bad = type(bad)(header=bad.header, height=bad.height, width=bad.width + 5,
                    fields=bad.fields, is_bigendian=bad.is_bigendian,
                    point_step=bad.point_step, row_step=bad.row_step, data=bad.data,
                    is_dense=bad.is_dense)
    ctx.inject("/points/georeferenced", "sensor_msgs/msg/PointCloud2", bad, T0)
    good = _geo_cloud(np.ones((10, 3)), T0 + SCAN_NS)
    ctx.inject("/points/georeferenced", "sensor_msgs/msg/PointCloud2", good, T0 + SCAN_NS)
    ctx.inject("/save_map", "std_msgs/msg/String", msgs.String(data=""), T0 + 2 * SCAN_NS)
    ctx.spin_until(T0 + 10 * SCAN_NS)
    # a later cloud pushes the waiting one out once it has waited max_wait_s
    ctx.inject("/points/georeferenced", "sensor_msgs/msg/PointCloud2",
               _geo_cloud(np.ones((10, 3)), T0 + 10 * SCAN_NS), T0 + 10 * SCAN_NS)
    acc = node.inputs.as_dict()
    text = json.dumps(acc)
    assert "truncated_data" in text or "bad_row_step" in text or "size" in text
    assert "no_odometry" in text and "no_output_dir" in text


def test_sensor_mode_is_lidar_odometry(scene):
    ctx = ReplayContext()
    node = MapBuildingNode(context=ctx, parameter_overrides={"input_mode": "sensor"})
    rng = np.random.default_rng(3)
    for i in range(8):
        pts = cast_scan(scene, _truth(i), rng=rng)
        cloud = pc2.create_cloud_xyz32(msgs.make_header(T0 + i * SCAN_NS, "base_link"), pts)
        ctx.inject("/points/georeferenced", "sensor_msgs/msg/PointCloud2", cloud,
                   T0 + i * SCAN_NS)
    rec = node.mapper.records[-1]
    assert rec.mode == "lidar_odometry"
    moved = rec.T_map_base[:3, 3]
    true = (np.linalg.inv(_truth(0)) @ _truth(7))[:3, 3]
    assert np.linalg.norm(moved - true) < 0.1


def test_planes_markers_published_on_change_at_most_per_period(scene):
    """map/planes is built on its timer only when the planar map changed: a 2 s drive with
    EM updates every keyframe gives about one MarkerArray per period, not one per scan,
    and the last state is published."""
    n = 20
    params = {"planes.enabled": True, "planes_publish_period_s": 0.5,
              "map_publish_period_s": 0.0}
    ctx = ReplayContext()
    node = MapBuildingNode(context=ctx, parameter_overrides=params)
    probe = Node("probe", context=ctx)
    got = []
    probe.create_subscription("visualization_msgs/msg/MarkerArray", "/map/planes",
                              got.append, QoS.transient_local())
    rng = np.random.default_rng(0)
    for i in range(n):
        stamp = T0 + i * SCAN_NS
        T = _truth(i)
        ctx.inject("/odometry/georeferenced", "nav_msgs/msg/Odometry",
                   convert.make_odometry(T, stamp, "map", "base_link", COV), stamp)
        pts = cast_scan(scene, T, rng=rng) @ T[:3, :3].T + T[:3, 3]
        ctx.inject("/points/georeferenced", "sensor_msgs/msg/PointCloud2",
                   _geo_cloud(pts, stamp), stamp + 1_000_000)
    ctx.spin_until(T0 + (n + 10) * SCAN_NS)
    version = node.mapper.planes_version
    assert version >= 5  # the planar map changed on many scans ...
    assert 2 <= len(got) <= 6  # ... and was published about every 0.5 s of 2.9 s
    last = got[-1].markers
    assert last[0].action == last[0].DELETEALL
    assert [mk.id for mk in last[1:]] == [p.id for p in node.mapper.planar_map.planes]
    ctx.spin_until(T0 + (n + 30) * SCAN_NS)
    assert len(got) <= 6  # nothing changed since: nothing republished


def test_prior_is_the_slerp_between_the_odometry_poses():
    ctx = ReplayContext()
    node = MapBuildingNode(context=ctx)
    Ta = make_T(Rotation.from_euler("xyz", [1.0, -2.0, 10.0], degrees=True), [1.0, 2.0, 3.0])
    Tb = make_T(Rotation.from_euler("xyz", [2.0, 1.0, 16.0], degrees=True), [2.0, 2.5, 3.2])
    covs = [COV * (k + 1) for k in range(3)]
    for k, T in enumerate((Ta, Tb, Tb)):
        ctx.inject("/odometry/georeferenced", "nav_msgs/msg/Odometry",
                   convert.make_odometry(T, T0 + k * SCAN_NS, "map", "base_link", covs[k]),
                   T0 + k * SCAN_NS)
    T, cov = node._prior(T0 + SCAN_NS // 4)
    from lidar_registration.se3 import PoseTrajectory

    ref = PoseTrajectory.from_matrices(np.array([T0, T0 + SCAN_NS]),
                                       np.stack([Ta, Tb])).pose_T(T0 + SCAN_NS // 4)
    assert np.allclose(T, ref, atol=1e-9)
    assert np.allclose(cov, covs[0])  # the nearest covariance
    assert np.allclose(node._prior(T0 + 3 * SCAN_NS // 4)[1], covs[1])
    assert np.allclose(node._prior(T0 + SCAN_NS)[0], Tb)
    assert node._prior(T0 - 1) is None and node._prior(T0 + 5 * SCAN_NS) is None


def test_planes_worker_failure_is_on_diagnostics_in_every_mode():
    """A planar-map worker that failed is named on /diagnostics, also while the mapping
    mode itself warns (GNSS lost): the key is set whatever the mode."""
    from types import SimpleNamespace

    node = MapBuildingNode(context=ReplayContext(),
                           parameter_overrides={"planes.enabled": True, "planes_worker": True})
    node.mapper.planar_map.error = "planar-map worker lost: killed"
    rec = SimpleNamespace(mode="lidar_odometry", fitness=0.9, inlier_rmse_m=0.02,
                          q_a_m=0.01, q_r_rad=0.001, quality_regime="ok", correction_m=0.0,
                          correction_deg=0.0, degenerate=False, min_eig_translation=0.5,
                          drift_sigma_m=0.1, time_ms=5.0, gated=False)
    node._diagnostics(rec)
    d = node.diagnostics.as_dict()
    assert d["values"]["planes_worker"] == "planar-map worker lost: killed"
    assert d["level"] == "WARN" and "GNSS lost" in d["message"]
    node.destroy_node()


@pytest.mark.parametrize("fields", [
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t_abs", "<f8")],
    [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4"), ("ring", "<u2")],  # 30 B
    [("i", "u1"), ("x", ">f4"), ("y", ">f4"), ("z", ">f4")],  # big-endian, unaligned
])
def test_cloud_is_read_as_read_xyz_does(fields):
    """The node reads the georeferenced cloud into coordinate rows: the same float64
    values as ``pc2.read_xyz`` (NaN rows dropped), whatever the layout."""
    from lidar_registration.nodes.map_building import _read_xyz_cols

    rng = np.random.default_rng(6)
    arr = np.zeros(1001, np.dtype(fields))
    for c in "xyz":
        arr[c] = rng.normal(0, 30, len(arr))
    arr["y"][::13] = np.nan
    arr["z"][5] = np.inf
    cloud = pc2.create_cloud_from_array(msgs.make_header(T0, "map"), arr)
    got = _read_xyz_cols(cloud)
    want, _ = pc2.read_xyz(cloud)
    assert got.shape == want.shape and got.dtype == np.float64
    assert np.array_equal(got, want)
    dense = pc2.create_cloud_from_array(msgs.make_header(T0, "map"), arr[:3])
    assert np.array_equal(_read_xyz_cols(dense), pc2.read_xyz(dense)[0])


def test_odometry_is_checked_on_arrival_and_converted_on_use():
    """A bad quaternion or a non-finite position is rejected when the odometry arrives
    (as before, the pose is no longer converted there); the poses _prior uses are
    converted once, to the matrix ``convert.pose_to_matrix`` gives."""
    ctx = ReplayContext()
    node = MapBuildingNode(context=ctx)
    Ta = make_T(Rotation.from_euler("xyz", [1.0, -2.0, 10.0], degrees=True), [1.0, 2.0, 3.0])
    bad_q = convert.make_odometry(Ta, T0, "map", "base_link", COV)
    bad_q.pose.pose.orientation.w = bad_q.pose.pose.orientation.x = 0.0
    bad_q.pose.pose.orientation.y = bad_q.pose.pose.orientation.z = 0.0
    bad_p = convert.make_odometry(Ta, T0 + 1, "map", "base_link", COV)
    bad_p.pose.pose.position.y = float("nan")
    node.on_odom(bad_q)
    node.on_odom(bad_p)
    rejected = json.dumps(node.inputs.as_dict())
    assert "bad_quaternion" in rejected and "non_finite" in rejected
    assert len(node.odom) == 0
    good = [convert.make_odometry(Ta, T0 + k * SCAN_NS, "map", "base_link", COV)
            for k in range(4)]
    for m in good:
        node.on_odom(m)
    assert all(not isinstance(e[1], np.ndarray) for e in node.odom)  # nothing converted yet
    T, _ = node._prior(T0 + SCAN_NS + SCAN_NS // 3)
    converted = [isinstance(e[1], np.ndarray) for e in node.odom]
    assert converted == [False, True, True, False]
    assert np.array_equal(node.odom[1][1], convert.pose_to_matrix(good[1].pose.pose))
    assert np.allclose(T, Ta, atol=1e-12)
