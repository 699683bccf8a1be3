"""Physics checks of the simulator, independent of every algorithm of the package."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from pyproj import Transformer
from scipy.spatial.transform import Rotation

from lidar_registration.sim import SimConfig, simulate_drive
from lidar_registration.sim.config import GNSS_GRADE_PARAMS, IMU_GRADE_PARAMS
from lidar_registration.sim.geodesy import LocalEnu
from lidar_registration.sim.sensors import simulate_gnss

G = np.array([0.0, 0.0, -9.80665])


@pytest.fixture(scope="module")
def moving():
    """Urban vlp16, 3 s at ~10 m/s into a left curve (coarse columns to stay fast)."""
    return simulate_drive(SimConfig(duration_s=3.0, seed=5, stationary_start_s=0.0,
                                    initial_speed_mps=10.0, start_offset_m=110.0,
                                    horizontal_resolution_deg=0.8, imu_grade="navigation"))


@pytest.fixture(scope="module")
def stationary():
    return simulate_drive(SimConfig(duration_s=1.0, seed=6, stationary=True,
                                    horizontal_resolution_deg=0.8))


def _strapdown(t, gyro, accel, R0, v0, p0):
    """Plain strapdown integration (trapezoid on rates, ENU treated as inertial)."""
    R, v, p = R0, v0.copy(), p0.copy()
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        w = 0.5 * (gyro[k] + gyro[k + 1])
        R_next = R * Rotation.from_rotvec(w * dt)
        a0 = R.apply(accel[k]) + G
        a1 = R_next.apply(accel[k + 1]) + G
        p = p + v * dt + (2 * a0 + a1) / 6 * dt ** 2
        v = v + 0.5 * (a0 + a1) * dt
        R = R_next
    return R, v, p


def test_imu_true_signals_integrate_back_to_the_trajectory(moving):
    imu, traj = moving.imu, moving.trajectory
    t = imu.t_s
    R0, v0, p0 = traj.rotation([t[0]])[0], traj.velocity(t[0]), traj.position(t[0])
    R, _, p = _strapdown(t, imu.gyro_true, imu.accel_true, R0, v0, p0)
    travelled = np.linalg.norm(traj.position(t[-1]) - p0)
    assert travelled > 10.0                                 # really moving and turning
    assert np.linalg.norm(p - traj.position(t[-1])) < 0.005
    assert (R.inv() * traj.rotation([t[-1]])[0]).magnitude() < 1e-4


def test_imu_measurements_integrate_within_the_noise_model(moving):
    imu, traj = moving.imu, moving.trajectory
    t = imu.t_s
    p0 = traj.position(t[0])
    R, _, p = _strapdown(t, imu.gyro, imu.accel, traj.rotation([t[0]])[0], traj.velocity(t[0]),
                         p0)
    T = t[-1] - t[0]
    grade = IMU_GRADE_PARAMS["navigation"]
    dt = t[1] - t[0]
    # 5 sigma of accel white noise (velocity random walk) + bias + tilt-from-gyro-bias terms.
    bound = 5 * (imu.accel_sigma * np.sqrt(dt) * T ** 1.5 / np.sqrt(3) +
                 0.5 * grade["accel_bias0"] * T ** 2 +
                 9.81 * grade["gyro_bias0"] * T ** 3 / 6) + 0.005
    err = np.linalg.norm(p - traj.position(t[-1]))
    assert err < bound
    # ... and the consumer grade of the same drive is measurably worse.
    noisy = simulate_drive(moving.config.replace(imu_grade="consumer", duration_s=3.0,
                                                 horizontal_resolution_deg=3.0))
    _, _, pc = _strapdown(t, noisy.imu.gyro, noisy.imu.accel, traj.rotation([t[0]])[0],
                          traj.velocity(t[0]), p0)
    assert np.linalg.norm(pc - traj.position(t[-1])) > err


def test_imu_noise_statistics_match_the_grade(moving):
    imu = moving.imu
    white_g = imu.gyro - imu.gyro_true - imu.gyro_bias
    white_a = imu.accel - imu.accel_true - imu.accel_bias
    assert np.std(white_g) == pytest.approx(imu.gyro_sigma, rel=0.1)
    assert np.std(white_a) == pytest.approx(imu.accel_sigma, rel=0.1)
    assert abs(np.mean(white_a)) < 5 * imu.accel_sigma / np.sqrt(white_a.size)


def test_stationary_imu_reads_gravity_and_zero_rate(stationary):
    imu = stationary.imu
    f = imu.accel_true
    assert np.allclose(np.linalg.norm(f, axis=1), 9.80665, atol=1e-6)
    assert np.allclose(imu.gyro_true, 0.0, atol=1e-9)


def test_measured_ranges_equal_mesh_distances_within_noise(moving):
    sigma = moving.lidar.range_sigma_m
    mesh = o3d.t.geometry.TriangleMesh(
        o3d.core.Tensor(moving.world.vertices.astype(np.float32)),
        o3d.core.Tensor(moving.world.triangles.astype(np.int32)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    resid, dist = [], []
    for scan in moving.scans[::5]:
        static = scan.label < 1000 + len(moving.world.static_objects) + 1
        static &= ~np.isin(scan.label, [1000 + o.id for o in moving.world.moving_objects])
        meas = np.linalg.norm(scan.points_lidar.astype(np.float64), axis=1)
        resid.append(meas - scan.true_range_m)
        pts = scan.hit_enu[static].astype(np.float32)
        dist.append(scene.compute_distance(o3d.core.Tensor(pts)).numpy())
    resid, dist = np.concatenate(resid), np.concatenate(dist)
    assert np.std(resid) == pytest.approx(sigma, rel=0.05)
    assert abs(np.mean(resid)) < 5 * sigma / np.sqrt(len(resid))
    assert np.percentile(dist, 99.9) < 1e-3                 # truth points lie on the mesh


def test_ground_hits_lie_on_the_terrain(moving):
    terrain = moving.world.terrain
    scan = moving.scans[10]
    ground = scan.label == 0
    p = scan.hit_enu[ground]
    dz = p[:, 2] - terrain.height(p[:, 0], p[:, 1])
    # road (0), lane markings (+5 mm), sidewalks (+15 cm): nothing else
    near = np.min(np.abs(dz[:, None] - np.array([0.0, 0.005, 0.15])[None]), axis=1)
    assert ground.sum() > 1000
    assert np.percentile(near, 99.5) < 0.01


def test_corridor_hits_on_planes_satisfy_the_plane_equations():
    drive = simulate_drive(SimConfig(scenario="corridor", duration_s=1.0, seed=2,
                                     stationary_start_s=0.2, horizontal_resolution_deg=0.8))
    planes = drive.world.planes
    n = np.array([p["normal"] for p in planes])
    d = np.array([p["offset"] for p in planes])
    hits = np.concatenate([s.hit_enu for s in drive.scans])
    lab = np.concatenate([s.label for s in drive.scans])
    resid = np.min(np.abs(hits @ n.T - d), axis=1)
    on_plane = resid < 1e-3
    assert on_plane.mean() > 0.8                             # mostly walls / floor / ceiling
    assert np.all(on_plane[lab == 0])                        # the floor is a plane


def test_gnss_fixes_back_convert_within_covariance(moving):
    gnss = moving.gnss
    o = moving.enu
    to_enu = Transformer.from_pipeline(
        f"+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert "
        f"+xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 +step +proj=topocentric "
        f"+ellps=WGS84 +lat_0={o.lat_deg} +lon_0={o.lon_deg} +h_0={o.h_m}")
    ok = gnss.valid
    e, n, u = to_enu.transform(gnss.llh[ok, 0], gnss.llh[ok, 1], gnss.llh[ok, 2])
    fix_enu = np.column_stack([e, n, u])
    t = gnss.t_s[ok]
    antenna = moving.trajectory.position(t) + moving.trajectory.rotation(t).apply(
        moving.calibration.gnss_lever_arm_m)
    z = (fix_enu - antenna) / gnss.sigma_enu
    assert np.all(np.abs(z) < 5.0)
    # Many independent realisations: the reported sigma is the actual one.
    rng = np.random.default_rng(0)
    lever = np.asarray(moving.calibration.gnss_lever_arm_m)
    errs = []
    for _ in range(100):
        g = simulate_gnss(moving.trajectory, gnss.t_s[:3], lever, "dgps", o,
                          np.zeros(3, bool), rng, (0, 0, 0, 0))
        errs.append(g.error_enu[0] / g.sigma_enu)
    errs = np.array(errs)
    assert np.std(errs, axis=0) == pytest.approx([1, 1, 1], abs=0.2)
    assert GNSS_GRADE_PARAMS["dgps"]["sigma_h"] == g.sigma_enu[0]


def test_gnss_frame_offset_is_applied_exactly(moving):
    off = moving.config.replace(gnss_frame_offset=(1.0, -2.0, 0.5, 90.0))
    lever = np.asarray(moving.calibration.gnss_lever_arm_m)
    t = moving.gnss.t_s[:5]
    g0 = simulate_gnss(moving.trajectory, t, lever, "rtk", moving.enu, np.zeros(5, bool),
                       np.random.default_rng(1), (0, 0, 0, 0))
    g1 = simulate_gnss(moving.trajectory, t, lever, "rtk", moving.enu, np.zeros(5, bool),
                       np.random.default_rng(1), off.gnss_frame_offset)
    p0 = LocalEnu(*moving.config.origin).from_geodetic(*g0.llh.T) - g0.error_enu
    p1 = LocalEnu(*moving.config.origin).from_geodetic(*g1.llh.T) - g1.error_enu
    expect = p0 @ Rotation.from_euler("z", 90, degrees=True).as_matrix().T + [1.0, -2.0, 0.5]
    assert np.allclose(p1, expect, atol=1e-6)


def test_point_times_span_the_sweep(moving):
    lid = moving.lidar
    col_dt = lid.period_s / lid.n_columns
    for scan in moving.scans:
        rel = scan.rel_time_ns * 1e-9
        assert rel.min() < 2 * col_dt
        assert rel.max() > lid.period_s - 2 * col_dt
        assert rel.max() < lid.period_s
        assert np.all(np.diff(scan.rel_time_ns) >= 0)         # firing order
        # The azimuth of every measured point follows its time (clockwise rotation).
        az = np.arctan2(scan.points_lidar[:, 1], scan.points_lidar[:, 0])
        expect = lid.azimuth_start_rad - 2 * np.pi * rel / lid.period_s
        assert np.max(np.abs(np.angle(np.exp(1j * (az - expect))))) < 1e-4


def _residual_in_start_frame(drive, scan):
    """Measured points mapped with the single sweep-start pose vs the true hit points."""
    t_start = (scan.start_true_ns - drive.t_to_ns(0)) * 1e-9
    R_b = drive.trajectory.rotation([t_start])[0]
    T_bl = drive.T_base_lidar
    o = drive.trajectory.position([t_start])[0] + R_b.apply(T_bl[:3, 3])
    R_l = R_b * Rotation.from_matrix(T_bl[:3, :3])
    mapped = o + R_l.apply(scan.points_lidar.astype(np.float64))
    return np.linalg.norm(mapped - scan.hit_enu, axis=1), scan.rel_time_ns * 1e-9


def test_stationary_vehicle_gives_unskewed_scans(stationary, moving):
    sigma = stationary.lidar.range_sigma_m
    for scan in stationary.scans:
        assert scan.stationary
        res, _ = _residual_in_start_frame(stationary, scan)
        assert np.percentile(res, 99.9) < 5 * sigma + 1e-3
    # The same check on a moving sweep: points late in the sweep are displaced by ~v*t.
    scan = moving.scans[-1]
    assert not scan.stationary
    res, rel = _residual_in_start_frame(moving, scan)
    late = rel > 0.9 * moving.lidar.period_s
    assert np.median(res[late]) > 0.5


def test_moving_object_returns_lie_in_their_truth_boxes(moving):
    inside_frac = []
    for scan in moving.scans[::3]:
        for obj in scan.objects:
            if not obj["moving"] or obj["n_returns"] < 10:
                continue
            pts = scan.hit_enu[scan.label == 1000 + obj["id"]]
            c, s = np.cos(obj["yaw_rad"]), np.sin(obj["yaw_rad"])
            local = (pts - obj["center_enu"]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            half = np.asarray(obj["size_lwh"]) / 2 + 0.3   # slack for the terrain slope
            inside_frac.append(np.mean(np.all(np.abs(local) <= half, axis=1)))
            assert len(pts) == obj["n_returns"]
    assert inside_frac and min(inside_frac) > 0.99


def test_odometry_scale_error(moving):
    odom, traj = moving.odom, moving.trajectory
    dist_odom = np.sum(odom.speed) / moving.config.odom_rate_hz
    t = np.linspace(0, moving.config.duration_s, 3001)
    true_dist = np.sum(np.linalg.norm(np.diff(traj.position(t), axis=0), axis=1))
    assert dist_odom * moving.calibration.odom_scale == pytest.approx(true_dist, rel=0.005)
    assert abs(dist_odom - true_dist) > 0.005 * true_dist      # the scale error is really there


def test_calibration_stops_hold_still_with_bounded_acceleration():
    from lidar_registration.sim.trajectory import Trajectory, speed_profile
    from lidar_registration.sim.world import build_world

    world = build_world("urban", 200.0, 1, n_stops=2)
    stops = [(s, 3.0) for s, _ in world.stops]
    t, s, v, a = speed_profile(world.centerline, 55.0, 10.0, 1.0, False, world.slow_zones,
                               s_start=world.start_station, stops=stops)
    still = v == 0.0
    edges = np.diff(np.concatenate([[0], still.astype(int), [0]]))
    runs = [(t[i], t[j - 1], s[i]) for i, j in zip(np.flatnonzero(edges == 1),
                                                   np.flatnonzero(edges == -1))]
    assert len(runs) == 3                                   # start + two stops
    for (t0, t1, s0), (station, dwell) in zip(runs[1:], stops):
        assert t1 - t0 == pytest.approx(dwell, abs=0.01)
        assert abs(s0 - station) < 1.0
    traj = Trajectory.from_centerline(world.centerline, world.terrain, t, s, v, a, -1.75)
    tt = np.linspace(0, 55, 55001)
    assert np.abs(traj.acceleration(tt)).max() < 5.0          # no spikes from the stops
    yaw = np.degrees(traj.euler([r[0] + 1.0 for r in runs])[:, 0])
    assert np.ptp(yaw) > 40.0                                 # the stops face other ways
    # The targets near every stop are in the world.
    starts = [world.start_station] + [st for st, _ in stops]
    centers = np.array([tg["center_enu"][:2] for tg in world.targets])
    for st in starts:
        p = world.centerline.offset([st], [0.0])[0]
        assert np.sum(np.linalg.norm(centers - p, axis=1) < 20) >= 5
