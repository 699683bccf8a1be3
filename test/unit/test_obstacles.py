"""Elevation grid, components, size filter and boxes against ray-cast scenes."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_registration.ground import GroundConfig, classify_ground
from lidar_registration.obstacle_scenes import PATTERNS, Box, Scene, SensorPattern
from lidar_registration.obstacles import (
    GRID_OBJECT,
    GRID_REJECTED,
    GRID_UNKNOWN,
    ObstacleDetectionConfig,
    density_threshold_for,
    detect_obstacles,
)


def _cfg(pattern: str, **kw) -> ObstacleDetectionConfig:
    mode = kw.pop("mode", "forward" if pattern == "4layer" else "360")
    return ObstacleDetectionConfig(
        mode=mode, ground=GroundConfig(sensor_height_m=PATTERNS[pattern].height_m), **kw)


def _fused(scene: Scene, pattern: str, n: int) -> np.ndarray:
    """n noisy sweeps of a static scene stacked (what temporal fusion produces)."""
    return np.vstack([scene.scan(pattern, noise_m=0.02, seed=i).points for i in range(n)])


def _nearest(det, xy) -> tuple[int, float]:
    d = np.hypot(det.centers[:, 0] - xy[0], det.centers[:, 1] - xy[1])
    i = int(np.argmin(d))
    return i, float(d[i])


def test_density_threshold_scales_with_fused_frames():
    cfg = ObstacleDetectionConfig()
    assert density_threshold_for(cfg, 6) == 4
    assert density_threshold_for(cfg, 12) == 8
    assert density_threshold_for(cfg, 3) == 2
    assert density_threshold_for(cfg, 1) == cfg.min_density
    assert density_threshold_for(ObstacleDetectionConfig(min_density=1), 1) == 1


@pytest.mark.parametrize("pattern", ["vlp16", "hdl64"])
def test_car_box(pattern):
    car = Box(15.0, 1.0, 4.5, 1.8, 1.5, yaw=0.0, label=1000)
    scene = Scene(boxes=[car])
    scan = scene.scan(pattern, noise_m=0.02)
    det = detect_obstacles(scan.points, _cfg(pattern))
    assert det.n_objects >= 1
    # the biggest object is the car; a sparse sensor may report a roof line apart, but
    # every object lies on the car
    order = np.argsort(-det.n_points)
    for k in order[1:]:
        assert abs(det.centers[k, 0] - car.x) <= car.length / 2 + 0.1
        assert abs(det.centers[k, 1] - car.y) <= car.width / 2 + 0.1
    main = order[0]
    det.centers, det.sizes, det.yaws = (det.centers[[main]], det.sizes[[main]],
                                        det.yaws[[main]])
    det.point_cluster = np.where(det.point_cluster == main, 0, -1)
    # the box centre lies in the true footprint (a partial view shifts it toward the
    # sensor)
    dx, dy = det.centers[0, :2] - (car.x, car.y)
    assert abs(dx) < car.length / 2 and abs(dy) < car.width / 2
    # height above the road: the highest car return (the sensor may not see the roof)
    top = scan.points[scan.labels == 1000, 2].max() + PATTERNS[pattern].height_m
    assert det.sizes[0, 2] == pytest.approx(top, abs=0.1)
    assert det.sizes[0, 1] <= 1.9 and det.sizes[0, 0] <= 4.7
    # every clustered point is a car point and lies in the box footprint
    mine = det.point_cluster == 0
    assert np.mean(scan.labels[mine] == 1000) > 0.98
    c, s = np.cos(det.yaws[0]), np.sin(det.yaws[0])
    d = scan.points[mine, :2] - det.centers[0, :2]
    u, v = d @ [c, s], d @ [-s, c]
    assert np.all(np.abs(u) <= det.sizes[0, 0] / 2 + 1e-6)
    assert np.all(np.abs(v) <= det.sizes[0, 1] / 2 + 1e-6)


def test_car_from_six_fused_4layer_frames():
    car = Box(18.0, -1.0, 4.5, 1.8, 1.5, yaw=0.0, label=1000)
    scene = Scene(boxes=[car])
    pts = _fused(scene, "4layer", 6)
    det = detect_obstacles(pts, _cfg("4layer"), n_frames=6)
    assert det.density_threshold == 4
    assert det.n_objects == 1
    assert abs(det.centers[0, 1] - (-1.0)) < 0.5 and det.centers[0, 0] < 18.0


def test_oriented_box_yaw():
    car = Box(14.0, 0.0, 4.5, 1.8, 1.5, yaw=np.radians(35.0), label=1000)
    scan = Scene(boxes=[car]).scan("hdl64", noise_m=0.01)
    det = detect_obstacles(scan.points, _cfg("hdl64", box_angle_steps=90))
    assert det.n_objects == 1
    err = (det.yaws[0] - car.yaw + np.pi / 2) % np.pi - np.pi / 2
    assert abs(np.degrees(err)) < 4.0


def test_pedestrian_next_to_a_pole_are_two_objects():
    ped = Box(12.0, 3.0, 0.5, 0.6, 1.75, label=1001)
    pole = Box(12.0, 4.4, 0.2, 0.2, 3.5, label=1)
    scan = Scene(boxes=[ped, pole]).scan("hdl64", noise_m=0.01)
    det = detect_obstacles(scan.points, _cfg("hdl64"))
    assert det.n_objects == 2
    i, d = _nearest(det, (12.0, 3.0))
    assert d < 0.4 and det.sizes[i, 2] == pytest.approx(1.75, abs=0.2)
    j, d = _nearest(det, (12.0, 4.4))
    top = scan.points[scan.labels == 1, 2].max() + PATTERNS["hdl64"].height_m
    assert j != i and d < 0.4 and det.sizes[j, 2] == pytest.approx(top, abs=0.1)


@pytest.mark.parametrize("height", [3.5, 12.0])
def test_building_facade_filtered(height):
    facade = Box(30.0, 9.0, 40.0, 0.5, height, label=1)
    car = Box(20.0, 0.0, 4.5, 1.8, 1.5, label=1000)
    scan = Scene(boxes=[facade, car]).scan("hdl64", noise_m=0.02)
    det = detect_obstacles(scan.points, _cfg("hdl64", lateral_m=12.0))
    # the façade is no object; the car in front of it is
    assert all(abs(c[1] - 9.0) > 1.0 for c in det.centers)
    assert det.n_objects == 1 and abs(det.centers[0, 1]) < 0.5
    if height < 4.0:   # low wall: rejected by the size filter, visible in the grid
        assert det.n_rejected >= 1
        assert (det.grid == GRID_REJECTED).sum() > 20
    assert (det.grid == GRID_OBJECT).sum() >= 2


def test_overhang_above_max_height_is_not_an_obstacle():
    bridge = Box(14.0, 0.0, 4.0, 8.0, 1.0, label=1, base_z=4.2)
    scan = Scene(boxes=[bridge]).scan("vlp16")
    det = detect_obstacles(scan.points, _cfg("vlp16"))
    assert (scan.labels == 1).sum() > 50
    assert det.n_objects == 0


def test_forward_mode_ignores_behind_360_sees_it():
    behind = Box(-12.0, 0.0, 4.5, 1.8, 1.5, label=1000)
    scan = Scene(boxes=[behind]).scan("vlp16", noise_m=0.01)
    fwd = detect_obstacles(scan.points, _cfg("vlp16", mode="forward"))
    full = detect_obstacles(scan.points, _cfg("vlp16"))
    assert fwd.n_objects == 0
    assert full.n_objects == 1 and full.centers[0, 0] < -9.0


def test_empty_and_all_ground_clouds():
    cfg = _cfg("vlp16")
    empty = detect_obstacles(np.zeros((0, 3)), cfg)
    assert empty.n_objects == 0 and (empty.grid == GRID_UNKNOWN).all()
    ground = detect_obstacles(Scene().scan("vlp16", noise_m=0.02).points, cfg)
    assert ground.n_objects == 0 and (ground.point_cluster == -1).all()
    assert (ground.grid == 0).sum() > 100


def test_nans_ignored():
    car = Box(15.0, 1.0, 4.5, 1.8, 1.5, label=1000)
    scan = Scene(boxes=[car]).scan("vlp16", noise_m=0.02)
    pts = scan.points.copy()
    pts[::5] = np.nan
    det = detect_obstacles(pts, _cfg("vlp16"))
    assert det.n_objects == 1
    assert (det.point_cluster[::5] == -1).all()
    ref = detect_obstacles(scan.points, _cfg("vlp16"))
    assert np.hypot(*(det.centers[0, :2] - ref.centers[0, :2])) < 0.3


def test_density_threshold_drops_sparse_clutter():
    rng = np.random.default_rng(3)
    ground = Scene().scan("vlp16", noise_m=0.02).points
    # isolated single returns 1 m above the road, 3 m apart: no cell reaches 2 points
    clutter = np.c_[rng.uniform(5, 40, 40), rng.uniform(-8, 8, 40), np.full(40, -0.8)]
    clutter[:, 0] = np.round(clutter[:, 0] / 3.0) * 3.0 + np.arange(40) * 0.0
    clutter = clutter[np.unique(np.round(clutter[:, :2] / 3.0), axis=0, return_index=True)[1]]
    det = detect_obstacles(np.vstack([ground, clutter]), _cfg("vlp16"), n_frames=6)
    assert det.n_objects == 0


def _sparse_patch(x0: float) -> np.ndarray:
    """Flat road plus 3 non-ground returns in each of 3 cells along y at x0 (a far car's
    rear face in 6 fused frames)."""
    gx, gy = np.meshgrid(np.arange(1.0, 50.0, 0.3), np.arange(-9.0, 9.0, 0.3))
    road = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)]
    road = road[(np.abs(road[:, 0] - x0 - 0.3) > 0.6) | (np.abs(road[:, 1] - 0.6) > 0.8)]
    cy = np.repeat([0.2, 0.6, 1.0], 3)
    face = np.c_[np.full(cy.size, x0 + 0.3), cy, np.tile([-1.2, -0.9, -0.6], 3)]
    return np.vstack([road, face])


def test_density_threshold_falls_with_range():
    g = GroundConfig(sensor_height_m=1.8)
    cfg = ObstacleDetectionConfig(ground=g, density_range_m=25.0, density_range_power=2.0)
    flat = ObstacleDetectionConfig(ground=g, density_range_m=0.0)
    far, near = _sparse_patch(42.0), _sparse_patch(12.0)
    # at 42 m the threshold is max(2, ceil(4 * (25/42)^2)) = 2: the 3-point cells count
    det = detect_obstacles(far, cfg, n_frames=6)
    assert det.n_objects == 1 and abs(det.centers[0, 0] - 42.3) < 0.5
    assert detect_obstacles(far, flat, n_frames=6).n_objects == 0
    # near the vehicle the full threshold (4) still rejects the same sparse cells
    assert detect_obstacles(near, cfg, n_frames=6).n_objects == 0
    with pytest.raises(ValueError):
        ObstacleDetectionConfig(density_range_m=-1.0)


@pytest.mark.parametrize("kw", [{"mode": "sideways"}, {"cell_length_m": 0.0},
                                {"density_threshold": 0}, {"min_cells": 0}])
def test_config_rejects_bad_values(kw):
    with pytest.raises(ValueError):
        ObstacleDetectionConfig(**kw)


def _face_frames(step_m: float, n: int = 6):
    """A flat road and a 1.8 m wide rear face (2 points per 0.4 m cell per frame) that
    moves ``step_m`` along x per frame; frames stacked as fusion does, newest first."""
    gx, gy = np.meshgrid(np.arange(2.0, 50.0, 0.3), np.arange(-9.0, 9.0, 0.3))
    road = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)]
    pts, age = [road], [np.zeros(len(road), int)]
    for a in range(n):
        x = 30.0 - step_m * a                       # age 0 is the newest position
        fy, fz = np.meshgrid(np.arange(-0.8, 0.9, 0.45), [-1.2, -0.6])
        face = np.c_[np.full(fy.size, x), fy.ravel(), fz.ravel()]
        pts.append(face)
        age.append(np.full(len(face), a))
    return np.vstack(pts), np.concatenate(age)


def test_recent_frames_recover_a_moving_object():
    # the method as published: one threshold over all fused points
    cfg = ObstacleDetectionConfig(ground=GroundConfig(sensor_height_m=1.8), recent_frames=0,
                                  min_newest_points=0, box_max_age=-1, density_range_m=0.0)
    static, age_s = _face_frames(0.0)
    assert detect_obstacles(static, cfg, n_frames=6, point_age=age_s).n_objects == 1
    moving, age_m = _face_frames(1.3)
    # smeared over 6.5 m, no cell reaches the six-frame threshold
    assert detect_obstacles(moving, cfg, n_frames=6, point_age=age_m).n_objects == 0
    cfg3 = ObstacleDetectionConfig(ground=GroundConfig(sensor_height_m=1.8), recent_frames=3,
                                   box_max_age=-1)
    det = detect_obstacles(moving, cfg3, n_frames=6, point_age=age_m)
    assert det.n_objects >= 1
    # no ghosts: nothing reported where the object only was in older frames (ages 3-5)
    assert det.centers[:, 0].min() > 30.0 - 1.3 * 3 + 0.2
    # with boxes from the newest frames the box sits at the newest positions
    cfg3b = ObstacleDetectionConfig(ground=GroundConfig(sensor_height_m=1.8), recent_frames=3,
                                    box_max_age=0)
    det = detect_obstacles(moving, cfg3b, n_frames=6, point_age=age_m)
    i = int(np.argmax(det.centers[:, 0]))
    assert det.centers[i, 0] == pytest.approx(30.0, abs=0.3)


# the simulator's bumper scanner: level, 0.55 m above the road; its lowest layer reaches the
# road only at ~26 m, everything nearer is objects
BUMPER = SensorPattern((-1.2, -0.4, 0.4, 1.2), 580, 145.0, 0.55, 0.0, 200.0)


def _bumper_cfg(**kw) -> ObstacleDetectionConfig:
    ground = kw.pop("ground", {})
    return ObstacleDetectionConfig(ground=GroundConfig(sensor_height_m=0.55, **ground), **kw)


def test_level_start_keeps_a_near_car_face_out_of_the_road():
    """A car's rings next to a bumper scanner are no road: the first band's line is held
    near the level road under the vehicle (truth: the ray-cast labels)."""
    scene = Scene(boxes=[Box(8.5, 0.0, 4.5, 1.8, 1.5, label=1000),
                         Box(14.0, -3.5, 4.5, 1.8, 1.5, label=1001)])
    scan = scene.scan(BUMPER, noise_m=0.02)
    car = scan.labels >= 1000
    acc = {}
    for level in (False, True):
        res = classify_ground(scan.points, GroundConfig(sensor_height_m=0.55,
                                                        level_start=level))
        acc[level] = float(np.mean(res.is_ground == (scan.labels == 0)))
        if level:
            assert np.mean(res.is_ground[car]) < 0.05
    assert acc[True] >= 0.97 and acc[True] > acc[False]


def test_row_of_parked_cars_split_into_cars():
    """Three parked cars 1.5 m apart: the unobserved cells between them bridge one component
    too long for any box; it is split into the cars instead of being dropped."""
    xs = (15.0, 21.0, 27.0)
    scene = Scene(boxes=[Box(x, 5.0, 4.5, 1.8, 1.5, label=1000 + k) for k, x in enumerate(xs)])
    pts = _fused(scene, BUMPER, 6)
    whole = detect_obstacles(pts, _bumper_cfg(split_oversize=False), n_frames=6)
    split = detect_obstacles(pts, _bumper_cfg(), n_frames=6)
    near = [_nearest(split, (x - 1.5, 5.0)) for x in xs] if split.n_objects else []
    assert not any(abs(c[1] - 5.0) < 1.5 for c in whole.centers)   # the row was dropped
    assert len({i for i, _ in near}) == 3 and all(d < 2.5 for _, d in near)
    for i, _ in near:
        assert split.sizes[i, 0] <= 4.8


def test_pedestrian_beside_a_wall_is_not_joined_through_its_shadow():
    """A pedestrian 0.7 m from a wall the bumper scanner sees only to ~1 m height: his
    shadow on the wall (unobserved cells beside him) bridges them sideways unless lateral
    gap filling is off."""
    ped = Box(14.0, -4.9, 0.5, 0.6, 1.75, label=1000)
    wall = Box(16.0, -6.3, 10.0, 0.3, 5.0, label=1)
    pts = _fused(Scene(boxes=[ped, wall]), BUMPER, 6)
    dets = {lat: detect_obstacles(pts, _bumper_cfg(gap_fill_lateral=lat), n_frames=6)
            for lat in (True, False)}
    _, d_joined = _nearest(dets[True], (14.0, -4.9))
    i, d = _nearest(dets[False], (14.0, -4.9))
    assert d < 0.5 and dets[False].sizes[i, 0] < 1.0
    assert d_joined > d


def test_unobserved_road_beside_a_pedestrian_does_not_join_him_to_a_pole():
    """The bumper scanner sees no road near the vehicle: the two cells between a pole and a
    pedestrian 2 m beyond it are unobserved, and each side's gap filling reaches one of
    them. Only cells in an obstacle's shadow bridge with ``gap_fill_shadow_deg``: the
    cell in front of the pedestrian, at another bearing than the pole, is free road."""
    ped = Box(14.4, -3.4, 0.5, 0.6, 1.75, label=1000)
    pole = Box(12.3, -4.2, 0.2, 0.2, 1.2, label=1)
    pts = _fused(Scene(boxes=[ped, pole]), BUMPER, 6)
    joined = detect_obstacles(pts, _bumper_cfg(gap_fill_shadow_deg=0.0), n_frames=6)
    apart = detect_obstacles(pts, _bumper_cfg(gap_fill_shadow_deg=1.0), n_frames=6)
    i, d = _nearest(joined, (14.4, -3.4))
    assert joined.sizes[i, 0] > 2.0 and d > 0.5            # pole and pedestrian as one
    i, d = _nearest(apart, (14.4, -3.4))
    assert d < 0.3 and apart.sizes[i, 0] < 1.0


def test_two_bridged_parked_cars_longer_than_a_car_are_split():
    """Two parked cars joined through the unobserved cells between them make one 10 m
    object within the size limits; a bridged component longer than ``split_length_m``
    falls back to its own cells' components: the two cars."""
    xs = (21.5, 28.0)
    scene = Scene(boxes=[Box(15.0, 5.0, 4.5, 1.8, 1.5, label=1000)]
                  + [Box(x, 5.0, 4.5, 1.8, 1.5, label=1001 + k) for k, x in enumerate(xs)])
    pts = _fused(scene, BUMPER, 6)
    joined = detect_obstacles(pts, _bumper_cfg(split_length_m=0.0), n_frames=6)
    split = detect_obstacles(pts, _bumper_cfg(), n_frames=6)
    assert joined.sizes[:, 0].max() > 8.0          # the two far cars as one object
    near = [_nearest(split, (x - 1.5, 5.0)) for x in xs]
    assert near[0][0] != near[1][0] and all(d < 2.5 for _, d in near)
    assert split.sizes[:, 0].max() <= 4.8


def test_weak_cells_bridge_a_sparse_car_side():
    """A car's side seen by one ring at 40 m: dense cells alternate with cells holding a
    single non-ground point. With ``gap_fill_weak`` the thin cells join the dense ones into
    one object; without, each dense cell is a one-cell component (below ``min_cells``)."""
    gx, gy = np.meshgrid(np.arange(0.1, 50.0, 0.3), np.arange(-9.9, 10.0, 0.35))
    road = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)]
    keep = ~((road[:, 0] > 39.5) & (road[:, 0] < 44.5) & (np.abs(road[:, 1] - 5.0) < 0.6))
    side = []
    for k, x0 in enumerate(np.arange(39.6, 44.4, 0.6)):     # one 0.6 m cell each
        n = 5 if k % 2 == 0 else 1
        side.append(np.c_[x0 + 0.05 + 0.1 * np.arange(n), np.full(n, 5.1),
                          np.full(n, -1.2)])
    pts = np.vstack([road[keep]] + side)
    cfg = ObstacleDetectionConfig(mode="forward", density_threshold=4,
                                  ground=GroundConfig(sensor_height_m=1.8,
                                                      estimate_sensor_height=False))
    on = detect_obstacles(pts, cfg, n_frames=6)
    off = detect_obstacles(pts, ObstacleDetectionConfig(
        mode="forward", density_threshold=4, gap_fill_weak=False, ground=cfg.ground),
        n_frames=6)
    assert off.n_objects == 0
    assert on.n_objects == 1
    assert abs(on.centers[0, 0] - 42.0) < 1.0 and on.sizes[0, 0] > 3.5


def test_boxes_of_the_newest_points_from_one_sort():
    """_oriented_boxes returns the boxes of all points and, from the same rotated points,
    those of each component's newest points: both as fitted on those points alone."""
    from lidar_registration.obstacles import _oriented_boxes

    rng = np.random.default_rng(5)
    comp = rng.integers(0, 6, 3000)
    comp[comp == 4] = 3                   # component 4 has no point at all
    yaw = comp * 0.4
    u, v = rng.uniform(-2.2, 2.2, comp.size), rng.uniform(-0.8, 0.8, comp.size)
    x = (10.0 * comp + u * np.cos(yaw) - v * np.sin(yaw)).astype(np.float32)
    y = (u * np.sin(yaw) + v * np.cos(yaw)).astype(np.float32)
    h = rng.uniform(0.0, 1.5, comp.size).astype(np.float32)
    z = (h - 1.8).astype(np.float32)
    newest = rng.random(comp.size) < 0.3
    newest[comp == 5] = False             # component 5: no newest point
    (c, s, w), new = _oriented_boxes(x, y, z, h, comp, 6, 18, newest)
    (c1, s1, w1), none = _oriented_boxes(x, y, z, h, comp, 6, 18)
    assert none is None
    np.testing.assert_allclose(c, c1, atol=1e-5)
    np.testing.assert_allclose(s, s1, atol=1e-5)
    (c2, s2, w2), _ = _oriented_boxes(x[newest], y[newest], z[newest], h[newest],
                                      comp[newest], 6, 18)
    cn, sn, wn, n_new = new
    assert np.array_equal(n_new, np.bincount(comp[newest], minlength=6))
    np.testing.assert_allclose(cn, c2, atol=1e-5)
    np.testing.assert_allclose(sn, s2, atol=1e-5)
    np.testing.assert_allclose(wn, w2, atol=1e-6)
    assert np.all(s[[0, 1, 2, 3], 0] > 4.0) and np.all(s[4] == 0)   # lengths ~4.4 m


def test_compact_labels_renumbers_in_order():
    from lidar_registration.obstacles import _compact_labels

    labels = np.array([[0, 7, 7], [3, 0, 12], [12, 0, 3]], dtype=np.int32)
    out, n = _compact_labels(labels)
    assert n == 3 and out.dtype == labels.dtype
    assert np.array_equal(out, [[0, 2, 2], [1, 0, 3], [3, 0, 1]])


def test_single_and_double_precision_detections_agree():
    """A float32 cloud (the node's) and the same cloud in float64 give the same objects."""
    scene = Scene(boxes=[Box(14.0, 0.5, 4.5, 1.8, 1.5, yaw=0.2, label=1000),
                         Box(25.0, -4.0, 0.6, 0.6, 1.7, label=1200)], curb_y_m=5.5)
    pts = _fused(scene, "4layer", 6)
    cfg = _cfg("4layer")
    a = detect_obstacles(pts.astype(np.float64), cfg, n_frames=6)
    b = detect_obstacles(pts.astype(np.float32), cfg, n_frames=6)
    assert a.n_objects == b.n_objects >= 1
    np.testing.assert_allclose(a.centers, b.centers, atol=0.01)


@pytest.mark.parametrize("mode", ["forward", "360"])
def test_shadow_of_obstacle_cells_from_their_corners(mode):
    """The cells behind an obstacle cell (cached per-cell corner bearings and ranges) are
    those a direct evaluation of the corners finds: per bearing bin the nearest obstacle
    cell's range; a cell around the origin casts no shadow."""
    import math

    from lidar_registration.obstacles import _shadowed

    cfg = ObstacleDetectionConfig(mode=mode)
    nx, ny = cfg.grid_shape
    rng = np.random.default_rng(2)
    obstacle = rng.random((nx, ny)) < 0.01
    got = _shadowed(obstacle, cfg)
    step = math.radians(cfg.gap_fill_shadow_deg)
    nearest = np.full(int(math.ceil(2 * math.pi / step)) + 1, np.inf)
    for i, j in zip(*np.nonzero(obstacle)):
        cx = cfg.x_min_m + (i + np.array([0, 1, 0, 1])) * cfg.cell_length_m
        cy = -cfg.lateral_m + (j + np.array([0, 0, 1, 1])) * cfg.cell_width_m
        ang = np.arctan2(cy, cx)
        if ang.max() - ang.min() >= 0.5 * np.pi:
            continue
        b = np.arange(int((ang.min() + np.pi) / step), int((ang.max() + np.pi) / step) + 1)
        nearest[b] = np.minimum(nearest[b], np.hypot(cx, cy).min())
    xc = cfg.x_min_m + (np.arange(nx) + 0.5) * cfg.cell_length_m
    yc = -cfg.lateral_m + (np.arange(ny) + 0.5) * cfg.cell_width_m
    bc = ((np.arctan2(yc[None, :], xc[:, None]) + np.pi) / step).astype(int)
    ref = np.hypot(xc[:, None], yc[None, :]) > nearest[bc]
    assert ref.sum() > 100
    assert np.array_equal(got, ref)


@pytest.mark.parametrize("margin", [2.0, -1.0])
def test_column_major_and_row_major_input_give_identical_results(margin):
    """The detector works on contiguous coordinate columns: row-major input is converted,
    column-major input (the node's) is used as it is; every output is the same, bit for
    bit, and the caller's array is left unchanged (also when every point is classified and
    the columns are the whole cloud's)."""
    scene = Scene(boxes=[Box(14.0, 0.5, 4.5, 1.8, 1.5, yaw=0.2, label=1000),
                         Box(25.0, -4.0, 0.6, 0.6, 1.7, label=1200)], curb_y_m=5.5)
    scans = [scene.scan("vlp16", noise_m=0.02, seed=i) for i in range(3)]
    pts = np.vstack([s.points for s in scans]).astype(np.float32)
    pts[::97] = np.nan
    ring = np.concatenate([s.ring for s in scans]).astype(np.uint16)
    age = np.repeat(np.arange(3), [len(s.points) for s in scans]).astype(np.uint8)
    cfg = _cfg("vlp16", ground_roi_margin_m=margin)
    row = np.ascontiguousarray(pts)
    col = np.ascontiguousarray(pts.T).T
    assert col.flags.f_contiguous and not col.flags.c_contiguous
    kept_row, kept_col = row.copy(), col.copy()
    a = detect_obstacles(row, cfg, n_frames=3, point_age=age, point_ring=ring)
    b = detect_obstacles(col, cfg, n_frames=3, point_age=age, point_ring=ring)
    assert a.n_objects >= 1
    for u, v in [(a.point_cluster, b.point_cluster), (a.centers, b.centers),
                 (a.sizes, b.sizes), (a.yaws, b.yaws), (a.grid, b.grid),
                 (a.ground.is_ground, b.ground.is_ground),
                 (a.ground.height_m, b.ground.height_m)]:
        assert u.dtype == v.dtype and u.tobytes() == v.tobytes()
    assert row.tobytes() == kept_row.tobytes()
    assert np.array_equal(col, kept_col, equal_nan=True)
