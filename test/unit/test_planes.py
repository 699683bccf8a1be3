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
    assert out["map.planes.truth_has_kinds"] == 0          # old truth: every surface counts
    assert out["map.planes.unmatched_count"] == 0
    assert out["map.planes.matched_count"] == len(m.planes)


def _truth_rect(pid, center, u, v, lu, lv, counted=True, kind="wall"):
    center, u, v = (np.asarray(x, float) for x in (center, u, v))
    n = np.cross(u, v)
    corners = [center + a * 0.5 * lu * u + b * 0.5 * lv * v
               for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return {"id": pid, "kind": kind, "normal": n.tolist(), "offset": float(n @ center),
            "corners_enu": [c.tolist() for c in corners], "counted": counted}


def _est(pid, center, normal, extent, u=(1, 0, 0)):
    from lidar_registration.planes import rectangle_corners

    n = np.asarray(normal, float)
    u = np.asarray(u, float)
    v = np.cross(n, u)
    return {"id": pid, "normal": n.tolist(), "center": list(center), "offset": float(
        n @ np.asarray(center, float)), "extent_m": list(extent),
        "corners": rectangle_corners(np.asarray(center, float), u, v, np.asarray(extent))
        .tolist()}


def test_evaluation_matches_normal_offset_and_overlap():
    """Matching needs normal, offset AND overlap; splits, misses and false surfaces show."""
    from lidar_registration.evaluation.planes import score

    ex, ey, ez = np.eye(3)
    truth = [_truth_rect(1, [10, 0, 0], ex, ey, 20, 10, kind="road"),
             _truth_rect(2, [10, 5, 2], ex, ez, 20, 4, kind="facade"),
             _truth_rect(3, [40, 5, 2], ex, ez, 20, 4, kind="facade"),
             _truth_rect(4, [70, 5, 2], ex, ez, 20, 4, counted=False, kind="back_wall")]
    est = [_est(0, [5, 0, 0.01], ez, [9, 9]), _est(1, [15, 0, 0.0], ez, [9, 9]),  # road split
           _est(2, [10, 5.02, 2], -ey, [19, 4]),                       # facade 2
           _est(3, [40, 5.5, 2], -ey, [19, 4]),                        # 0.5 m off: no match
           _est(4, [100, 5, 2], -ey, [10, 4]),                         # coplanar, elsewhere
           _est(5, [70, 5, 2], -ey, [19, 4])]                          # an uncounted truth
    out = score(est, truth)
    assert out["map.planes.count"] == 6 and out["map.planes.true_count"] == 3
    assert out["map.planes.matched_count"] == 3
    assert out["map.planes.matched_uncounted"] == 1
    assert out["map.planes.unmatched_count"] == 2
    assert out["map.planes.true_found"] == 2 and out["map.planes.true_missed"] == 1
    assert out["map.planes.split_count"] == 1
    assert out["map.planes.true_count.facade"] == 2
    assert out["map.planes.true_found.facade"] == 1
    assert out["map.planes.true_found.road"] == 1


def test_sim_truth_lists_every_planar_surface_with_kinds():
    """The simulator lists façades, end walls, ground pieces, the underpass... each planar
    within the tolerance (checked on its own tagged mesh triangles)."""
    from lidar_registration.sim.world import PLANAR_TOLERANCE_M, build_world

    w = build_world("urban", 120.0, 1)
    kinds = {p["kind"] for p in w.planes}
    assert {"facade", "end_wall", "back_wall", "road", "sidewalk", "curb", "underpass_slab",
            "underpass_wall", "underpass_face"} <= kinds
    assert set(w.plane_triangles) == {p["id"] for p in w.planes}
    for p in w.planes:
        tri = w.plane_triangles[p["id"]]
        v = w.vertices[w.triangles[tri].ravel()]
        dev = np.abs(v @ np.asarray(p["normal"]) - p["offset"])
        assert dev.max() <= PLANAR_TOLERANCE_M + 1e-6, (p["kind"], dev.max())
    # triangles belong to one surface at most
    all_tris = np.concatenate(list(w.plane_triangles.values()))
    assert len(all_tris) == len(np.unique(all_tris))
    c = build_world("corridor", 100.0, 1)
    assert sorted(p["kind"] for p in c.planes) == ["ceiling", "floor"] + ["wall"] * 6


def test_sim_observation_rule_counts_from_the_hits():
    from lidar_registration.sim.world import PLANE_OBSERVATION_RULE, observe_planes

    ex, ey, ez = np.eye(3)
    planes = [_truth_rect(1, [0, 0, 0], ex, ey, 20, 10), _truth_rect(2, [0, 5, 2], ex, ez, 20, 4),
              _truth_rect(3, [30, 0, 0], ex, ey, 20, 10), _truth_rect(4, [0, 9, 0], ex, ez, 20, 1)]
    rng = np.random.default_rng(0)
    big = np.c_[rng.uniform(-10, 10, 5000), rng.uniform(-5, 5, 5000), np.zeros(5000)]
    few = np.c_[rng.uniform(-10, 10, 50), np.full(50, 5.0), rng.uniform(0, 4, 50)]
    strip = np.c_[rng.uniform(-10, 10, 3000), np.full(3000, 9.0), rng.uniform(-0.1, 0.1, 3000)]
    hits = np.vstack([big, few, strip])
    pid = np.r_[np.full(5000, 1), np.full(50, 2), np.full(3000, 4)]
    observe_planes(planes, pid, hits)
    by = {p["id"]: p for p in planes}
    assert by[1]["counted"] and by[1]["n_returns"] == 5000
    assert abs(by[1]["observed_area_m2"] - 200) < 10
    assert abs(by[1]["observed_extent_m"][0] - 20) < 1 and abs(by[1]["observed_extent_m"][1]
                                                             - 10) < 0.5
    assert not by[2]["counted"]                                # too few returns
    assert not by[3]["counted"] and by[3]["n_returns"] == 0    # never seen
    assert not by[4]["counted"]                                # a 0.2 m strip: too narrow
    assert by[4]["observed_extent_m"][1] < PLANE_OBSERVATION_RULE["min_width_m"]


def test_keyframe_policy_skips_updates_closer_than_the_distance():
    scene = ps.corridor()
    rng = np.random.default_rng(0)
    scans = ps.drive(scene, [2, 0, 0], [12, 0, 0], 0.5, rng=rng)
    m = OnlinePlanarMap(PlanarMapConfig(keyframe_distance_m=2.0))
    applied = [m.update(p, o) for p, o in scans]
    assert applied[0] and sum(applied) == 6                     # 0, 2, 4, ... 10 m
    assert m.planes and m.explained_fraction > 0.9
    slow = OnlinePlanarMap(PlanarMapConfig(keyframe_distance_m=2.0, keyframe_max_skip=1))
    applied = [slow.update(p, o) for p, o in scans[:9]]          # 0.5 m apart
    assert applied == [True, False, True, False, True, False, True, False, True]
    with pytest.raises(ValueError):
        PlanarMapConfig(keyframe_max_skip=-1)


def test_curved_ground_is_continued_not_lost():
    """An undulating ground (sag 9 cm over 40 m, like the urban terrain): thick surfaces
    stop growing and the rest seeds anew, instead of the whole ground being removed."""
    rng = np.random.default_rng(2)
    m = OnlinePlanarMap(PlanarMapConfig())
    for x in np.arange(0.0, 80.0, 1.0):
        g = np.c_[rng.uniform(x - 15, x + 15, 6000), rng.uniform(-8, 8, 6000)]
        z = 0.4 * np.sin(2 * np.pi * g[:, 0] / 160.0) + rng.normal(0, 0.01, len(g))
        m.update(np.c_[g, z], np.array([x, 0.0, 2.0]))
    assert m.explained_fraction > 0.9, m.explained_fraction
    assert all(p.rms_m <= 1.25 * 0.03 for p in m.planes)


def _curved_facade_map(seed_min_radius_m, seed):
    """A façade along a bend (radius 40 m, 30 m long, 6 m tall) passed from 15 m."""
    rng = np.random.default_rng(seed)
    m = OnlinePlanarMap(PlanarMapConfig(seed_min_radius_m=seed_min_radius_m))
    radius = 40.0
    for k in range(6):
        ang = rng.uniform(-0.15 * 100 / radius, 0.15 * 100 / radius, 3000)
        r = radius + rng.normal(0, 0.01, len(ang))
        pts = np.c_[r * np.cos(ang), r * np.sin(ang), rng.uniform(0, 6, len(ang))]
        m.update(pts, np.array([radius - 15.0, 2.0 * k - 5, 1.5]))
    return m


@pytest.mark.parametrize("seed", [4, 5])
def test_curved_facade_seeds_in_smaller_tiles(seed):
    """10 m and 5 m seed tiles of a façade along a bend are too thick; halving once more
    (2.5 m tiles) seeds it; stopping at 5 m (the former rule) leaves it mostly unexplained."""
    assert _curved_facade_map(2.5, seed).explained_fraction > 0.95
    assert _curved_facade_map(5.0, seed).explained_fraction < 0.5
    with pytest.raises(ValueError):
        PlanarMapConfig(seed_min_radius_m=0.0)


def test_sim_returns_carry_their_surface_and_the_observation():
    """Each simulated return knows its truth surface (the hit lies on that plane); the
    writer's observation marks the corridor's surfaces seen from the drive as counted."""
    from lidar_registration.sim.config import SimConfig
    from lidar_registration.sim.drive import simulate_drive
    from lidar_registration.sim.writer import _observed_planes

    drive = simulate_drive(SimConfig(scenario="corridor", duration_s=0.5, seed=1,
                                     horizontal_resolution_deg=2.0))
    pid = np.concatenate([s.plane_id for s in drive.scans])
    hits = np.concatenate([s.hit_enu for s in drive.scans])
    by = {p["id"]: p for p in drive.world.planes}
    on = pid >= 0
    assert on.mean() > 0.8
    n = np.array([by[i]["normal"] for i in pid[on]])
    d = np.array([by[i]["offset"] for i in pid[on]])
    assert np.abs(np.einsum("ij,ij->i", hits[on], n) - d).max() < 1e-3
    obs = _observed_planes(drive.world.planes, pid, drive.scans)
    assert all("counted" in p and "n_returns" in p for p in obs)
    assert {p["kind"] for p in obs if p["counted"]} >= {"floor", "ceiling", "wall"}
    assert "counted" not in drive.world.planes[0]            # the world is not modified


def test_ransac_scores_in_blocks_as_in_one_product(monkeypatch):
    """The hypothesis scoring runs on blocks of rows (OpenBLAS's one-thread size): the
    same plane and inliers as the single product over all rows."""
    import lidar_registration.planes as planes_mod

    rng = np.random.default_rng(3)
    wall = np.c_[rng.uniform(0, 20, 1200), np.full(1200, 5.0), rng.uniform(0, 4, 1200)]
    wall[:, 1] += rng.normal(0, 0.02, 1200)
    ground = np.c_[rng.uniform(0, 20, 900), rng.uniform(-5, 5, 900), rng.normal(0, 0.02, 900)]
    P = np.vstack([wall, ground, rng.uniform(-5, 20, (300, 3))])
    assert len(P) > 1500   # the hypotheses are scored on 1500 of them: several blocks
    out = []
    for mnk in (planes_mod._BLAS_SERIAL_MNK, 1 << 40):   # blocks | one product
        monkeypatch.setattr(planes_mod, "_BLAS_SERIAL_MNK", mnk)
        out.append(OnlinePlanarMap(PlanarMapConfig(seed=5))._ransac(P, 0.075))
    (n0, d0, in0), (n1, d1, in1) = out
    assert np.allclose(n0, n1, atol=1e-12) and abs(d0 - d1) < 1e-9
    assert np.array_equal(in0, in1) and in0.sum() > 800
