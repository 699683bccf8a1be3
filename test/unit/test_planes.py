"""Online EM planar map on ray-cast synthetic planar scenes with known surfaces."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import planar_scenes as ps  # noqa: E402

from lidar_registration.planes import (  # noqa: E402
    OnlinePlanarMap,
    PlanarMapConfig,
    voxel_downsample,
)


def _normal_errors_deg(planes, truth):
    """For each estimated plane: angle to the nearest true plane (normal and offset)."""
    errs = []
    for p in planes:
        best = None
        for t in truth:
            ang = np.rad2deg(np.arctan2(np.linalg.norm(np.cross(p.normal, t["normal"])),
                                        abs(p.normal @ t["normal"])))
            off = abs(p.center @ t["normal"] - t["offset"])  # estimated centre to true plane
            if ang < 5 and off < 0.2 and (best is None or ang < best):
                best = ang
        errs.append(np.inf if best is None else best)
    return np.array(errs)


def _run(scene, start, end, step, offset=np.zeros(3), seed=1, config=None):
    rng = np.random.default_rng(seed)
    m = OnlinePlanarMap(config or PlanarMapConfig())
    active = []
    for pts, o in ps.drive(scene, start, end, step, rng=rng):
        m.update(pts + offset, o + offset)
        active.append(m.active_points)
    return m, active


@pytest.fixture(scope="module")
def corridor_map():
    scene = ps.corridor()
    return scene, _run(scene, [2, 0, 0], [58, 0, 0], 1.0)


def test_corridor_count_explained_normals(corridor_map):
    scene, (m, _) = corridor_map
    planes = m.planes
    assert abs(len(planes) - len(scene)) <= 0.1 * len(scene)
    assert m.explained_fraction >= 0.95
    err = _normal_errors_deg(planes, scene)
    assert np.all(err < 0.5), err
    # every true surface is found
    for t in scene:
        assert any(abs(abs(p.normal @ t["normal"]) - 1) < 1e-3
                   and abs(p.offset - np.sign(p.normal @ t["normal"]) * t["offset"]) < 0.05
                   for p in planes)


def test_corridor_rectangles_match_extents(corridor_map):
    scene, (m, _) = corridor_map
    floor = [p for p in m.planes if p.normal[2] > 0.99 and abs(p.offset) < 0.1]
    assert len(floor) == 1
    ext = sorted(floor[0].extent)
    assert abs(ext[1] - 56.0) < 6.0  # seen from x = 2 .. 58 with the near rings: most of 60 m
    assert abs(ext[0] - 4.0) < 0.3
    c = floor[0].corners
    assert np.allclose(c @ floor[0].normal, floor[0].offset, atol=1e-9)


def test_active_set_stays_bounded(corridor_map):
    _, (m, active) = corridor_map
    # constant work: the active set does not grow with the number of steps
    assert max(active[-10:]) < 2.0 * np.median(active[5:15])
    assert m.points_seen > 5 * max(active)


def test_urban_count_and_explained():
    scene = ps.urban()
    m, _ = _run(scene, [2, 0, 0], [118, 0, 0], 2.0)
    assert abs(len(m.planes) - len(scene)) <= max(1, round(0.1 * len(scene)))
    err = _normal_errors_deg(m.planes, scene)
    assert np.median(err) < 0.5
    assert m.explained_fraction >= 0.9


def test_stable_ids_and_json_roundtrip(corridor_map):
    scene = ps.corridor()
    rng = np.random.default_rng(3)
    m = OnlinePlanarMap()
    scans = ps.drive(scene, [5, 0, 0], [25, 0, 0], 1.0, rng=rng)
    for pts, o in scans[:10]:
        m.update(pts, o)
    ids_before = {p.id: p.normal for p in m.planes if p.support > 500}
    for pts, o in scans[10:]:
        m.update(pts, o)
    ids_after = {p.id: p.normal for p in m.planes}
    kept = 0
    for pid, n in ids_before.items():
        now = m.resolve_id(pid)  # a surface keeps its id unless merged into an older one
        assert now <= pid and ids_after[now] @ n > 0.999
        kept += now == pid
    assert kept >= 4
    doc = json.loads(json.dumps(m.to_json()))
    assert doc["schema"] == "lidar_registration/planes/1"
    assert doc["count"] == len(doc["planes"]) == len(m.planes)
    for p in doc["planes"]:
        n = np.array(p["normal"])
        assert abs(np.linalg.norm(n) - 1) < 1e-9
        assert np.allclose(np.array(p["corners"]) @ n, p["offset"], atol=1e-6)


def test_large_map_coordinates_keep_precision():
    """UTM-sized coordinates: same planes as near the origin (internal origin)."""
    scene = ps.corridor(length=30)
    offset = np.array([500000.0, 5400000.0, 300.0])
    m, _ = _run(scene, [2, 0, 0], [28, 0, 0], 1.0, offset=offset)
    err = _normal_errors_deg(
        m.planes, [dict(t, offset=t["offset"] + t["normal"] @ offset) for t in scene])
    assert np.all(err < 0.5)


def test_normals_face_the_sensor(corridor_map):
    _, (m, _) = corridor_map
    for p in m.planes:
        # sensor drove along y = 0, z = 1.5 inside the corridor
        assert p.normal @ (np.array([30.0, 0, 1.5]) - p.center) > 0


def test_bad_input_is_ignored_not_fatal():
    m = OnlinePlanarMap()
    m.update(np.full((10, 3), np.nan), np.zeros(3))
    m.update(np.zeros((0, 3)), np.zeros(3))
    m.update(np.ones((5, 3)), np.array([np.nan, 0, 0]))
    assert m.planes == [] and m.explained_fraction == 0.0


def test_config_validation():
    with pytest.raises(ValueError, match="sigma_m"):
        PlanarMapConfig(sigma_m=0)
    with pytest.raises(ValueError, match="settled_probability"):
        PlanarMapConfig(settled_probability=1.0)


def test_voxel_downsample_one_point_per_voxel():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 2, (5000, 3))
    q = voxel_downsample(p, 0.5)
    assert len(q) == 64
    keys = np.floor(q / 0.5)
    assert len(np.unique(keys, axis=0)) == 64


def test_markers_serialize_with_stable_ids(corridor_map):
    from lidar_registration import msgs
    from lidar_registration.planes import planes_to_markers

    _, (m, _) = corridor_map
    arr = planes_to_markers(m.planes, "map", 5_000_000_000)
    back = msgs.deserialize(msgs.serialize(arr), "visualization_msgs/msg/MarkerArray")
    assert back.markers[0].action == back.markers[0].DELETEALL
    assert [mk.id for mk in back.markers[1:]] == [p.id for p in m.planes]
    for mk, p in zip(back.markers[1:], m.planes):
        assert mk.header.frame_id == "map"
        assert np.allclose([mk.pose.position.x, mk.pose.position.y, mk.pose.position.z],
                           p.center)
        assert abs(mk.scale.x - p.extent[0]) < 1e-9


def test_evaluation_planes_metrics(tmp_path, corridor_map):
    from types import SimpleNamespace

    from lidar_registration.evaluation import planes as ev

    scene, (m, _) = corridor_map
    truth = SimpleNamespace(planes=[
        {"id": k, "normal": t["normal"].tolist(), "offset": t["offset"],
         "corners_enu": [(t["center"] + su * t["half"][0] * t["u"]
                          + sv * t["half"][1] * t["v"]).tolist()
                         for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]}
        for k, t in enumerate(scene)])
    assert ev.compute(tmp_path, truth) == {}
    (tmp_path / "planes.json").write_text(json.dumps(m.to_json()))
    out = ev.compute(tmp_path, truth)
    assert out["map.planes.count"] == len(m.planes)
    assert out["map.planes.true_count"] == len(scene)
    assert out["map.planes.true_found"] == len(scene)
    assert out["map.planes.normal_error_deg"] < 0.5
    assert abs(out["map.planes.explained_fraction"] - m.explained_fraction) < 1e-12
