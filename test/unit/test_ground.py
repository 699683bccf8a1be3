"""Ground removal against ray-cast scenes with per-point truth labels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lidar_registration.ground import (
    GroundConfig,
    classify_ground,
    estimate_sensor_height,
    zvar_ground,
)
from lidar_registration.obstacle_scenes import PATTERNS, Box, Scene

CAR = Box(14.0, 0.5, 4.5, 1.8, 1.5, yaw=0.2, label=1000)


def _accuracy(scan, result) -> float:
    return float(np.mean(result.is_ground == (scan.labels == 0)))


def _cfg(pattern: str, **kw) -> GroundConfig:
    return GroundConfig(sensor_height_m=PATTERNS[pattern].height_m, **kw)


@pytest.mark.parametrize("pattern", ["4layer", "vlp16"])
def test_flat_road_is_ground(pattern):
    scan = Scene().scan(pattern, noise_m=0.02)
    res = classify_ground(scan.points, _cfg(pattern))
    assert _accuracy(scan, res) >= 0.995


@pytest.mark.parametrize("pattern,grade", [("4layer", 0.06), ("vlp16", 0.06), ("vlp16", 0.03)])
def test_slope_ahead_followed(pattern, grade):
    # a ramp ahead: the grade grows from 0 at 10 m to `grade` at 70 m (a vertical curve)
    scene = Scene(slope_start_m=10.0, slope_grade=grade, slope_transition_m=60.0)
    scan = scene.scan(pattern, noise_m=0.02)
    res = classify_ground(scan.points, _cfg(pattern))
    # a single flat line from the origin would lose the ramp: at 50 m it is ~0.8 m up
    ahead = (scan.labels == 0) & (scan.points[:, 0] > 25.0) & (np.abs(scan.points[:, 1]) < 15)
    assert ahead.sum() > 20
    assert np.mean(res.is_ground[ahead]) >= 0.95
    assert _accuracy(scan, res) >= 0.96


def test_flat_single_line_fails_on_slope_reference():
    """The per-band profile is needed: one band (the plain method) misses the ramp."""
    scene = Scene(slope_start_m=10.0, slope_grade=0.06, slope_transition_m=60.0)
    scan = scene.scan("vlp16", noise_m=0.02)
    chained = classify_ground(scan.points, _cfg("vlp16"))
    single = classify_ground(scan.points, _cfg("vlp16", band_edges_m=[0.0, 200.0],
                                               sector_deg=360.0))
    assert _accuracy(scan, chained) > _accuracy(scan, single) + 0.02


@pytest.mark.parametrize("pattern", ["4layer", "vlp16"])
def test_curb_and_sidewalk_are_ground(pattern):
    """The road and the sidewalk beyond a 0.15 m curb are ground (the curb face between
    them is static structure: within the tolerance, and without a ring field nothing
    tells it from the road)."""
    scan = Scene(curb_y_m=4.0, curb_height_m=0.15).scan(pattern, noise_m=0.02)
    res = classify_ground(scan.points, _cfg(pattern))
    ground = scan.labels == 0
    side = (np.abs(scan.points[:, 1]) > 4.2) & ground
    assert side.sum() > 50
    assert np.mean(res.is_ground[side]) >= 0.97
    assert np.mean(res.is_ground[ground]) >= 0.97


@pytest.mark.parametrize("pattern", ["vlp16", "hdl64"])
def test_car_points_not_ground(pattern):
    scan = Scene(boxes=[CAR]).scan(pattern, noise_m=0.01)
    res = classify_ground(scan.points, _cfg(pattern))
    car = scan.labels == 1000
    high = car & (res.height_m > 0.3)
    assert car.sum() > 30
    # the car body above the ground tolerance is obstacle, the road around it ground
    assert not res.is_ground[high].any()
    assert np.mean(res.is_ground[scan.labels == 0]) >= 0.995
    # heights above the road match the truth within noise (road at z = -mount height)
    true_h = scan.points[car, 2] + PATTERNS[pattern].height_m
    assert np.median(np.abs(res.height_m[car] - true_h)) < 0.05


def test_all_ground_and_empty():
    scan = Scene().scan("vlp16")
    res = classify_ground(scan.points, _cfg("vlp16"))
    assert res.n_ground == len(scan.points)
    empty = classify_ground(np.zeros((0, 3)), _cfg("vlp16"))
    assert empty.is_ground.shape == (0,) and empty.height_m.shape == (0,)


def test_nans_are_never_ground_and_do_not_change_the_rest():
    scan = Scene(boxes=[CAR]).scan("vlp16", noise_m=0.01)
    pts = scan.points.copy()
    bad = np.zeros(len(pts), bool)
    bad[::17] = True
    pts[bad, 1] = np.nan
    pts[bad[::-1], 2] = np.inf
    res = classify_ground(pts, _cfg("vlp16"))
    invalid = ~np.all(np.isfinite(pts), axis=1)
    assert invalid.sum() > 100
    assert not res.is_ground[invalid].any()
    assert np.isnan(res.height_m[invalid]).all()
    ref = classify_ground(scan.points[~invalid], _cfg("vlp16"))
    assert np.mean(ref.is_ground == res.is_ground[~invalid]) > 0.995


def test_sensor_height_estimated_from_a_wrong_prior():
    scan = Scene(boxes=[CAR]).scan("vlp16", noise_m=0.02)
    h = estimate_sensor_height(scan.points, prior_m=1.5, search_m=0.6)
    assert h == pytest.approx(1.8, abs=0.03)
    # a pitched forward scanner sees its road as a tilted line: intercept, not mode
    scan4 = Scene().scan("4layer", noise_m=0.01)
    assert estimate_sensor_height(scan4.points, 0.8, 0.6) == pytest.approx(0.5, abs=0.05)
    # no supporting points: the prior comes back
    assert estimate_sensor_height(np.zeros((0, 3)), 1.7, 0.5) == 1.7


def test_wrong_prior_still_classifies():
    scan = Scene(curb_y_m=4.0).scan("vlp16", noise_m=0.02)
    res = classify_ground(scan.points, GroundConfig(sensor_height_m=1.4))
    assert res.sensor_height_m == pytest.approx(1.8, abs=0.05)
    assert _accuracy(scan, res) >= 0.97


def test_zvar_alternative():
    scan = Scene(boxes=[CAR]).scan("hdl64", noise_m=0.01)
    cfg = _cfg("hdl64", method="zvar")
    res = classify_ground(scan.points, cfg)
    assert res.method == "zvar"
    car = scan.labels == 1000
    # the car roof is flat but high: not ground
    roof = car & (scan.points[:, 2] > -1.9 + 1.3)
    assert roof.sum() > 10 and not res.is_ground[roof].any()
    assert _accuracy(scan, res) >= 0.97
    assert zvar_ground(np.full((4, 3), np.nan), cfg).n_ground == 0


def test_reflectance_keeps_bright_points_in_the_histogram():
    scan = Scene().scan("vlp16", noise_m=0.01)
    refl = np.full(len(scan.points), 0.1)
    res = classify_ground(scan.points, _cfg("vlp16", use_reflectance=True), reflectance=refl)
    assert _accuracy(scan, res) >= 0.995


@pytest.mark.parametrize("kw", [{"method": "hough"}, {"pitch_min_deg": 5.0, "pitch_max_deg": 1.0},
                                {"band_edges_m": [1.0, 5.0]}, {"band_m": 0.0},
                                {"sector_deg": 0.0}, {"face_min_m": 0.1, "face_max_m": 0.05}])
def test_config_rejects_bad_values(kw):
    with pytest.raises(ValueError):
        GroundConfig(**kw)


def _rings(radii, z, az_span=(-np.pi, np.pi), n=720):
    az = np.linspace(az_span[0], az_span[1], n, endpoint=False)
    return np.vstack([np.c_[r * np.cos(az), r * np.sin(az), np.full(n, zr)]
                      for r, zr in zip(radii, np.broadcast_to(z, len(radii)))])


def test_compact_far_arc_is_not_road():
    """A single short arc far out (one ring on a car at 45 m) that lies on the road line
    extrapolated from the near rings (the road itself curves away below it) is road by
    height; by its azimuth extent (4 degrees of a 10 degree sector) it is not."""
    radii = np.array([6.7, 7.8, 9.3, 11.2, 14.0, 18.5, 27.4])
    road = _rings(radii, -1.8 - 0.01 * radii)
    car = _rings([45.0], -1.8 - 0.45, az_span=(np.radians(-2), np.radians(2)), n=40)
    far_ring = _rings([70.0], -1.8 - 0.7 - 0.6)     # the road 0.6 m below the line there
    pts = np.vstack([road, car, far_ring])
    is_car = np.r_[np.zeros(len(road), bool), np.ones(len(car), bool),
                   np.zeros(len(far_ring), bool)]
    base = classify_ground(pts, GroundConfig(sensor_height_m=1.8))
    assert base.is_ground[is_car].mean() > 0.5      # the plain profile takes it for road
    res = classify_ground(pts, GroundConfig(sensor_height_m=1.8, compact_max_coverage=0.3))
    assert not res.is_ground[is_car].any()
    assert res.is_ground[~is_car][: len(road)].mean() > 0.995


def test_lowest_line_takes_the_far_road_ring_not_a_car_ring():
    """Beyond the last near ring a far band holds a car's ring (many points, 0.3 m above
    the road) and the road's own ring farther out (fewer points): the line with most
    points is the car ring; the lowest line with enough support is the road."""
    radii = np.array([6.7, 7.8, 9.3, 11.2, 14.0, 18.5, 27.4])
    road = _rings(radii, -1.8 - 0.01 * radii)
    # the car ring lies on the road line continued; the road there is below it (a crest)
    car = _rings([44.0], -1.8 - 0.44, az_span=(np.radians(-4), np.radians(4)), n=120)
    far = _rings([55.0], -1.8 - 0.55 - 0.45, az_span=(np.radians(-5), np.radians(5)), n=40)
    pts = np.vstack([road, car, far])
    is_car = np.r_[np.zeros(len(road), bool), np.ones(len(car), bool),
                   np.zeros(len(far), bool)]
    base = classify_ground(pts, GroundConfig(sensor_height_m=1.8, lowest_line_fraction=0.0,
                                             occluder_height_m=0.0))
    assert base.is_ground[is_car].mean() > 0.5        # the most-points line: the car
    res = classify_ground(pts, GroundConfig(sensor_height_m=1.8, lowest_line_fraction=0.25,
                                            occluder_height_m=0.0))
    assert not res.is_ground[is_car].any()
    assert res.is_ground[~is_car].mean() > 0.99


@pytest.mark.parametrize(("grade", "x_car"), [(-0.05, 40.0), (-0.05, 50.0), (-0.07, 45.0)])
def test_ring_occluder_finds_a_car_bumper_on_a_downhill(grade, x_car):
    """A car at 45 m on a road falling away ahead: its only returns (the grazing -3 deg
    ring on its lowest decimetres) lie on the road line continued from the near rings;
    the same ring reaches the road metres farther beside the car, so its own ring shows
    it above the road. Without the ring index the test cannot run."""
    scene = Scene(boxes=[Box(x_car, 0.5, 4.5, 1.8, 1.5, label=1001)], slope_start_m=15.0,
                  slope_grade=grade, slope_transition_m=30.0)
    scan = scene.scan("vlp16")
    car = scan.labels >= 1000
    cfg = GroundConfig(sensor_height_m=PATTERNS["vlp16"].height_m)
    assert car.sum() >= 8
    plain = classify_ground(scan.points, cfg)
    assert plain.is_ground[car].mean() > 0.9
    res = classify_ground(scan.points, cfg, ring=scan.ring)
    assert not res.is_ground[car].any()
    assert res.profile["n_occluder_points"] >= car.sum()
    assert res.is_ground[scan.labels == 0].mean() > 0.97
    off = classify_ground(scan.points, GroundConfig(
        sensor_height_m=PATTERNS["vlp16"].height_m, occluder_height_m=0.0), ring=scan.ring)
    assert off.is_ground[car].mean() > 0.9


@pytest.mark.parametrize("pattern", ["vlp16", "4layer", "hdl64"])
def test_ring_occluder_keeps_a_flat_street_with_curbs(pattern):
    """Flat road, curbs and sidewalks, cars: no road or sidewalk point is taken for an
    occluder (the sidewalk's 0.15 m is below the threshold; the rays beyond the scene's
    edge have no return, which counts as beyond range only up to the gap range)."""
    scene = Scene(boxes=[Box(30.0, -4.0, 4.5, 1.8, 1.5, label=1001),
                         Box(45.0, 0.0, 4.5, 1.8, 1.5, label=1002)], curb_y_m=5.5)
    scan = scene.scan(pattern, noise_m=0.02)
    cfg = GroundConfig(sensor_height_m=PATTERNS[pattern].height_m, face_min_m=0.0)
    plain = classify_ground(scan.points, cfg)
    res = classify_ground(scan.points, cfg, ring=scan.ring)
    ground = scan.labels == 0
    assert res.is_ground[ground].mean() >= plain.is_ground[ground].mean() - 0.002
    assert res.is_ground[~ground].mean() <= plain.is_ground[~ground].mean()


def test_roi_classifies_only_the_region_and_keeps_its_result():
    """Ground classified only inside a region: the same labels there as on the whole
    cloud (the profile is chained outward), the rest not ground with a NaN height."""
    scene = Scene(boxes=[Box(15.0, 1.0, 4.5, 1.8, 1.5, label=1001)], curb_y_m=5.5)
    scan = scene.scan("vlp16", noise_m=0.02)
    cfg = GroundConfig(sensor_height_m=PATTERNS["vlp16"].height_m)
    p = scan.points
    roi = (p[:, 0] > -2.0) & (p[:, 0] < 52.0) & (np.abs(p[:, 1]) < 12.0)
    full = classify_ground(p, cfg)
    part = classify_ground(p, cfg, roi=roi)
    inner = roi & (p[:, 0] > 0.0) & (np.abs(p[:, 1]) < 10.0)
    assert (part.is_ground[inner] == full.is_ground[inner]).mean() > 0.995
    assert not part.is_ground[~roi].any()
    assert np.isnan(part.height_m[~roi]).all()
    assert part.valid.all() and part.profile["n_classified"] == int(roi.sum())


def test_ring_field_of_any_kind_never_crashes():
    """Float rings with NaN, huge or negative values, a ring array of the wrong length:
    the occluder test renumbers, skips or ignores them, it never raises."""
    scan = Scene(boxes=[Box(45.0, 0.0, 4.5, 1.8, 1.5, label=1001)]).scan("vlp16")
    cfg = GroundConfig(sensor_height_m=PATTERNS["vlp16"].height_m)
    nan_rings = scan.ring.astype(float)
    nan_rings[::5] = np.nan
    for ring in (nan_rings, np.full(scan.ring.size, np.nan), np.full(scan.ring.size, 7e4),
                 -scan.ring.astype(np.int32), scan.ring[:10]):
        res = classify_ground(scan.points, cfg, ring=ring)
        assert res.is_ground[scan.labels == 0].mean() > 0.98


def test_single_precision_azimuth_matches_arctan2():
    """The classifier's float32 azimuth (numpy's arctan of y/x plus the quadrant) agrees
    with np.arctan2 in every quadrant, on the axes (also -0.0) and at the origin."""
    from lidar_registration.ground import _atan2

    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(0, 30, 5000), [0, 0, 0, -0.0, -0.0, 1, -1, -1, 5, -5]])
    y = np.concatenate([rng.normal(0, 30, 5000), [1, -1, 0, 2, -2, 0, 0, -0.0, 1e-9, -1e-9]])
    x, y = x.astype(np.float32), y.astype(np.float32)
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    got = _atan2(y, x)
    assert got.dtype == np.float32
    d = np.abs(got - ref)
    d = np.minimum(d, 2 * np.pi - d)      # +-pi on the negative x axis
    assert d.max() < 1e-6


def test_band_index_matches_searchsorted():
    from lidar_registration.ground import _band_index

    edges = np.asarray(GroundConfig().band_edges_m)
    r = np.concatenate([np.linspace(0, 130, 2001), edges, edges - 1e-4]).astype(np.float32)
    ref = np.clip(np.searchsorted(edges, r, side="right") - 1, 0, edges.size - 2)
    assert np.array_equal(_band_index(r, edges), ref)


def test_column_test_matches_local_structure_points():
    """The column test on single columns (the default path) flags the same candidates as
    the general local_structure_points (which also does the step test)."""
    from lidar_registration.ground import _column_points, local_structure_points

    scene = Scene(boxes=[CAR, Box(20.0, -5.0, 0.2, 0.2, 6.0, label=1)], curb_y_m=5.0)
    scan = scene.scan("vlp16", noise_m=0.02)
    cfg = _cfg("vlp16")
    res = classify_ground(scan.points, dataclasses.replace(cfg, column_height_m=0.0))
    h = res.height_m.astype(np.float64)
    x, y = (scan.points[:, k].astype(np.float32) for k in range(2))
    got = _column_points(x, y, res.height_m.astype(np.float32), res.is_ground,
                         dataclasses.replace(cfg, column_relative=False))
    ref = local_structure_points(scan.points[:, :2], np.where(h < cfg.column_top_m, h, np.nan),
                                 res.is_ground, cfg.step_cell_m, cfg.step_extent_m, 0.0,
                                 cfg.column_height_m, cand_top=cfg.ground_tolerance_m)
    assert ref.sum() > 10
    assert (got != ref).sum() <= 2       # cell edges in single vs double precision


@pytest.mark.parametrize("pattern", ["4layer", "vlp16"])
def test_single_and_double_precision_input_agree(pattern):
    """A float32 cloud is classified in single precision, a float64 one in double: the
    labels agree (up to a few points on a threshold)."""
    scan = Scene(boxes=[CAR], curb_y_m=5.0).scan(pattern, noise_m=0.02)
    cfg = _cfg(pattern)
    a = classify_ground(scan.points.astype(np.float64), cfg, ring=scan.ring)
    b = classify_ground(scan.points.astype(np.float32), cfg, ring=scan.ring)
    assert a.height_m.dtype == np.float64 and b.height_m.dtype == np.float32
    assert np.mean(a.is_ground != b.is_ground) < 1e-3


@pytest.mark.parametrize("pattern", ["vlp16", "hdl64"])
def test_curb_faces_by_their_ring(pattern):
    """The face test (ring field): most returns on the curb face (static structure) are
    no longer ground, few road or sidewalk returns are lost (sidewalk returns just behind
    a curb that a ring crosses at a grazing angle), accuracy does not drop; the faces'
    heights are NaN (no obstacle cells along the curb), and objects are unchanged."""
    scene = Scene(boxes=[Box(12.0, 1.0, 4.5, 1.8, 1.5, label=1001)], curb_y_m=4.0)
    scan = scene.scan(pattern, noise_m=0.02)
    cfg = _cfg(pattern)
    off = classify_ground(scan.points, dataclasses.replace(cfg, face_min_m=0.0), ring=scan.ring)
    on = classify_ground(scan.points, cfg, ring=scan.ring)
    face, ground = scan.labels == 1, scan.labels == 0
    assert face.sum() > 100 and off.is_ground[face].mean() > 0.9
    assert on.is_ground[face].mean() < 0.5
    assert on.is_ground[ground].mean() > off.is_ground[ground].mean() - 0.03
    assert _accuracy(scan, on) >= _accuracy(scan, off)
    flagged = off.is_ground & ~on.is_ground
    assert np.isnan(on.height_m[flagged]).all() and on.profile["n_face_points"] > 0
    from lidar_registration.obstacles import ObstacleDetectionConfig, detect_obstacles

    det = [detect_obstacles(scan.points, ObstacleDetectionConfig(mode="360", ground=c),
                            point_ring=scan.ring)
           for c in (cfg, dataclasses.replace(cfg, face_min_m=0.0))]
    assert det[0].n_objects == det[1].n_objects >= 1
    np.testing.assert_allclose(det[0].centers, det[1].centers, atol=1e-6)


def test_relative_column_takes_a_wall_foot_below_the_road_line():
    """A wall whose rings lie at -0.36, -0.08, 0.19 and 0.47 m around the road line (the line
    runs above its foot): only the top ring rises past the band, so the plain column test
    keeps the three lower rings as road; measured from a candidate below the line, the two
    lower ones are a column (the one at 0.19 m is not below the line: plain test). A cell
    without any point above the band (a dip in the road) and a flat road cell stay road."""
    from lidar_registration.ground import _column_points

    cfg = GroundConfig()
    wall = [(10.1, 3.1, h) for h in (-0.36, -0.08, 0.19, 0.47)]
    dip = [(12.1, -2.1, h) for h in (-0.30, -0.02, 0.10)]
    road = [(5.1 + 0.05 * i, 0.1, 0.01 * (i % 3 - 1)) for i in range(4)]
    pts = np.array(wall + dip + road, dtype=np.float32)
    x, y, h = (np.ascontiguousarray(pts[:, k]) for k in range(3))
    cand = h <= cfg.ground_tolerance_m
    rel = _column_points(x, y, h, cand, cfg)
    plain = _column_points(x, y, h, cand, dataclasses.replace(cfg, column_relative=False))
    assert rel.tolist() == [True, True, False, False] + [False] * 3 + [False] * 4
    assert not plain.any()
    # two raised points in the cell: the plain test flags every candidate of it, both agree
    h2 = h.copy()
    h2[2] = 0.3
    assert _column_points(x, y, h2, h2 <= 0.2, cfg)[:2].all()
    assert np.array_equal(_column_points(x, y, h2, h2 <= 0.2, cfg)[:2],
                          _column_points(x, y, h2, h2 <= 0.2,
                                         dataclasses.replace(cfg, column_relative=False))[:2])


@pytest.mark.parametrize("pattern", ["vlp16", "hdl64"])
def test_region_ring_tests_equal_the_whole_cloud_ones(pattern):
    """The ring tests of the classified region with the line sweep's range and azimuth (the
    node's path: the cloud's other returns gathered as a second part) flag exactly what the
    whole-cloud tests flag there; only the region's candidates can be faces. vlp16: many
    upward returns (the used ones are gathered); hdl64: few (all the region's returns take
    part in place, the others in a group of their own); also with a float ring field with
    NaN rings."""
    from lidar_registration.ground import _polar, _ring_tests, _ring_tests_sub

    scene = Scene(boxes=[CAR, Box(30.0, -3.0, 4.5, 1.8, 1.5, label=1001)], curb_y_m=4.0)
    scan = scene.scan(pattern, noise_m=0.02)
    pts = scan.points.astype(np.float32)
    valid = np.ones(len(pts), dtype=bool)
    cfg = _cfg(pattern)
    sub = np.flatnonzero(np.abs(pts[:, 1]) < 12.0)
    x, y, z = (np.ascontiguousarray(pts[sub, k]) for k in range(3))
    in_place = 4 * np.count_nonzero((z < 0) & (x >= -5.0)) >= 3 * sub.size
    assert in_place == (pattern == "hdl64")       # both paths are covered
    frame = np.arange(len(pts)) % 2          # two "source frames"
    ring_f = scan.ring.astype(np.float32)
    ring_f[::97] = np.nan
    for fr, ring in ((None, scan.ring), (frame, scan.ring), (frame, ring_f)):
        ref = _ring_tests(pts, valid, ring, fr, cfg, -5.0, True, True)
        got = _ring_tests_sub(pts, valid, ring, fr, cfg, -5.0, True, True, sub, None,
                              x, z, *_polar(x, y), np.ones(sub.size, dtype=bool))
        assert ref[1].sum() > 20 and ref[0].sum() > 0
        assert np.array_equal(ref[0][sub], got[0]) and np.array_equal(ref[1][sub], got[1])
    for occ, face, gap in ((True, False, True), (False, True, True), (True, True, False)):
        c2 = dataclasses.replace(cfg, occluder_gap_far=gap)
        ref = _ring_tests(pts, valid, scan.ring, frame, c2, -5.0, occ, face)
        got = _ring_tests_sub(pts, valid, scan.ring, frame, c2, -5.0, occ, face, sub, None,
                              x, z, *_polar(x, y), np.ones(sub.size, dtype=bool))
        assert np.array_equal(ref[0][sub], got[0]) and np.array_equal(ref[1][sub], got[1])
    tested = np.zeros(sub.size, dtype=bool)
    tested[::2] = True
    part = _ring_tests_sub(pts, valid, scan.ring, None, cfg, -5.0, True, True, sub, None,
                           x, z, *_polar(x, y), tested)
    ref = _ring_tests(pts, valid, scan.ring, None, cfg, -5.0, True, True)
    assert np.array_equal(part[1], ref[1][sub] & tested)
    assert np.array_equal(part[0], ref[0][sub])


def test_fit_subsample_draws_and_canonical_dtype():
    """The cached subsample draws are those of a fresh generator; an equal but distinct
    float32 dtype object (a structured field's, a pickle's) is replaced by numpy's own (the
    fast path of ``np.maximum.at`` needs it), without a copy."""
    import pickle

    from lidar_registration.ground import _as_points, _uniform

    for n in (10, 5000, 300_000, 17):
        assert np.array_equal(_uniform(n), np.random.default_rng(0).random(n))
    dt = pickle.loads(pickle.dumps(np.dtype(np.float32)))
    a = np.zeros((4, 3), dtype=dt)
    assert a.dtype == np.float32 and a.dtype is not np.dtype(np.float32)
    v = _as_points(a)
    assert v.dtype is np.dtype(np.float32) and np.shares_memory(v, a)


def test_fit_subsample_indices_and_histogram_rows():
    """The subsample's indices from the sorted draws are those of the direct comparison;
    the sweep histogram (one flat running sum) counts each line's points as a direct count
    does."""
    import math

    from lidar_registration.ground import _sweep_histogram, _uniform, _uniform_below

    for n in (100, 5000, 140_000, 300_000):
        for t in (0.0, 0.002, 0.05, 0.3, 0.95):
            ref = np.flatnonzero(_uniform(n) < t)
            assert np.array_equal(np.sort(_uniform_below(n, t)), ref)
    rng = np.random.default_rng(3)
    s = rng.integers(0, 6, 3000)
    dr = (rng.random(3000) * 40 + 0.5).astype(np.float32)
    dz = rng.normal(0, 1.5, 3000).astype(np.float32)
    t_min, step, n_bins = math.radians(-10), math.radians(0.5), 41
    got = _sweep_histogram(s, dr, dz.copy(), 0.1, t_min, step, n_bins, 6)
    th = np.float32(t_min) + np.float32(step) * np.arange(n_bins, dtype=np.float32)
    ref = np.zeros((6, n_bins), dtype=np.int64)
    for k in range(n_bins):              # per line: points within ±0.1 m of it
        lo = np.arctan((dz - np.float32(0.1)) / dr)
        hi = np.arctan((dz + np.float32(0.1)) / dr)
        inside = (lo <= th[k] + 1e-6) & (hi >= th[k] - 1e-6)
        ref[:, k] = np.bincount(s[inside], minlength=6)
    assert np.abs(got - ref).max() <= 2 and (got == ref).mean() > 0.98   # bin edges only
    assert got.sum() > 1000


def test_column_points_match_a_per_cell_reference():
    """The column test (raised points counted per cell, the relative test only in the cells
    of candidates below the road line) equals a direct per-cell evaluation."""
    from lidar_registration.ground import _column_points

    rng = np.random.default_rng(5)
    n = 4000
    x = rng.uniform(-3, 3, n).astype(np.float32)
    y = rng.uniform(-3, 3, n).astype(np.float32)
    h = rng.choice([-0.4, -0.1, 0.0, 0.1, 0.3, 0.6, 2.5], n).astype(np.float32)
    h += rng.normal(0, 0.02, n).astype(np.float32)
    cand = h <= 0.2
    cfg = GroundConfig()
    got = _column_points(x, y, h, cand, cfg)
    cell = np.floor((np.stack([x, y], 1) + cfg.step_extent_m) / cfg.step_cell_m).astype(int)
    key = cell[:, 0] * 100_000 + cell[:, 1]
    rise = cfg.ground_tolerance_m + cfg.column_height_m
    ref = np.zeros(n, dtype=bool)
    for c in np.unique(key):
        idx = np.flatnonzero(key == c)
        n_high = np.count_nonzero((h[idx] > rise) & (h[idx] < cfg.column_top_m))
        for i in idx[cand[idx]]:
            if n_high >= 2:
                ref[i] = True
            elif n_high == 1 and h[i] < 0:
                low = h[idx][h[idx] <= rise]
                ref[i] = bool(low.max() > h[i] + rise)
    assert ref.sum() > 50 and (ref & (h < 0)).sum() > 5
    assert np.array_equal(got, ref)


def test_columns_are_copies_and_column_major_input_classifies_the_same():
    from lidar_registration.ground import _column_major, _columns

    scene = Scene(boxes=[Box(12.0, 2.0, 4.5, 1.8, 1.5, label=1000)], curb_y_m=5.5)
    scan = scene.scan("vlp16", noise_m=0.02, seed=0)
    pts = scan.points.astype(np.float32)
    col = _column_major(pts)
    assert col.flags.f_contiguous and np.array_equal(col, pts)
    assert _column_major(col) is col               # already column-major: no copy
    for c in _columns(col, None):                  # whole-cloud columns: copies, not views
        assert c.flags.c_contiguous and not np.shares_memory(c, col)
    cfg = GroundConfig(sensor_height_m=PATTERNS["vlp16"].height_m)
    a = classify_ground(pts, cfg, ring=scan.ring)
    b = classify_ground(col, cfg, ring=scan.ring)
    assert a.is_ground.tobytes() == b.is_ground.tobytes()
    assert a.height_m.tobytes() == b.height_m.tobytes()
