"""Direct georeferencing equation, interpolation, frames and datum."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration.geodesy import Datum, LocalFrame, utm_epsg_for
from lidar_registration.georeference import (
    CalibrationConfig,
    GeoreferenceConfig,
    georeference_points,
    georeferenced_array,
    load_calibration_yaml,
)
from lidar_registration.se3 import PoseTrajectory

T0 = 1_700_000_000_000_000_000


def _static_traj(R, t):
    stamps = np.array([T0, T0 + 1_000_000_000])
    return PoseTrajectory(stamps, Rotation.from_matrix(np.stack([R, R])), np.stack([t, t]))


def test_hand_built_lever_arm_and_boresight():
    # boresight: yaw +90 deg; lever (1, 2, 3); vehicle at (100, 200, 5) heading north (yaw 90)
    calib = CalibrationConfig(lever_arm_m=[1.0, 2.0, 3.0], boresight_rpy_deg=[0.0, 0.0, 90.0])
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    traj = _static_traj(Rz90, np.array([100.0, 200.0, 5.0]))
    p_L = np.array([[10.0, 0.0, 0.0], [0.0, 0.0, -2.0]])
    stamps = np.array([T0 + 100, T0 + 500_000_000])
    for slice_s in (0.0, 0.0002):
        out, valid = georeference_points(traj, p_L, stamps, calib.T_base_lidar,
                                         slice_s=slice_s)
        # R_bore (10,0,0) = (0,10,0); + lever = (1,12,3); R_nav -> (-12, 1, 3); + t
        assert out[0] == pytest.approx([88.0, 201.0, 8.0], abs=1e-9)
        # (0,0,-2) -> (0,0,-2) + (1,2,3) = (1,2,1) -> (-2,1,1) + t
        assert out[1] == pytest.approx([98.0, 201.0, 6.0], abs=1e-9)
        assert valid.all()


def test_boresight_convention_is_xyz_extrinsic():
    calib = CalibrationConfig(boresight_rpy_deg=[0.3, -0.2, 0.4])
    expected = Rotation.from_euler("xyz", [0.3, -0.2, 0.4], degrees=True).as_matrix()
    assert np.allclose(calib.R_base_lidar, expected)
    T = calib.T_base_lidar
    back = CalibrationConfig.from_T_base_lidar(T)
    assert back.boresight_rpy_deg == pytest.approx([0.3, -0.2, 0.4], abs=1e-9)


def _rotating_traj(omega=1.0, v=(10.0, 2.0, 0.5), rate_hz=200.0, dur=1.0):
    """Constant yaw rate + constant velocity: Slerp / linear interpolation are exact."""
    t = np.arange(0.0, dur + 1e-9, 1.0 / rate_hz)
    stamps = T0 + np.round(t * 1e9).astype(np.int64)
    rot = Rotation.from_euler("z", (omega * t)[:, None]) * Rotation.from_euler("x", 0.02)
    trans = np.outer(t, v) + np.array([5.0, -3.0, 1.0])
    return PoseTrajectory(stamps, rot, trans), omega, np.asarray(v)


def test_per_point_time_moving_vehicle_matches_closed_form():
    traj, omega, v = _rotating_traj()
    rng = np.random.default_rng(0)
    n = 20000
    ts = np.sort(rng.uniform(0.2, 0.3, n))  # a 0.1 s scan
    stamps = T0 + np.round(ts * 1e9).astype(np.int64)
    p_L = rng.uniform(-100, 100, (n, 3)).astype(np.float32).astype(np.float64)  # a LiDAR's f32
    calib = CalibrationConfig(lever_arm_m=[0.4, -0.2, 1.3], boresight_rpy_deg=[0.3, -0.2, 0.4])
    q = p_L @ calib.R_base_lidar.T + np.asarray(calib.lever_arm_m)
    tq = (stamps - T0) * 1e-9
    R_true = Rotation.from_euler("z", (omega * tq)[:, None]) * Rotation.from_euler("x", 0.02)
    expected = R_true.apply(q) + np.outer(tq, v) + np.array([5.0, -3.0, 1.0])
    exact, _ = georeference_points(traj, p_L, stamps, calib.T_base_lidar, slice_s=0.0)
    fast, valid = georeference_points(traj, p_L, stamps, calib.T_base_lidar, slice_s=0.0002)
    assert valid.all()
    assert np.abs(exact - expected).max() < 1e-8
    # node-blend bound: (w d)^2 / 8 * r = (1 * 2e-4)^2 / 8 * 175 m ~ 1e-6 m, plus the float32
    # rotation arithmetic: 1e-7 rad * 175 m ~ 2e-5 m
    assert np.abs(fast - expected).max() < 3e-5
    # and using one pose for the whole scan would be wrong by metres: the test can fail
    one, _ = georeference_points(traj, p_L, np.full(n, stamps[0]), calib.T_base_lidar)
    assert np.abs(one - expected).max() > 1.0


def test_node_blend_is_independent_of_point_order_and_chunking():
    """Time-ordered points (a sweep) take the run-length path, shuffled ones the gather
    path; clouds larger than one chunk and with invalid points mixed in: the same result,
    within the node-blend + float32 bound of the exact Slerp."""
    traj, _, _ = _rotating_traj()
    rng = np.random.default_rng(3)
    n = 50_000                                            # > 3 chunks
    stamps = T0 + np.sort(rng.integers(200_000_000, 300_000_000, n))
    p_L = rng.uniform(-100, 100, (n, 3)).astype(np.float32)
    p_L[::997] = np.nan                                   # invalid points in between
    T = CalibrationConfig(lever_arm_m=[0.4, -0.2, 1.3],
                          boresight_rpy_deg=[0.3, -0.2, 0.4]).T_base_lidar
    exact, ok = georeference_points(traj, p_L, stamps, T, slice_s=0.0)
    fast, ok_f = georeference_points(traj, p_L, stamps, T, slice_s=0.0002)
    perm = rng.permutation(n)
    shuf, ok_s = georeference_points(traj, p_L[perm], stamps[perm], T, slice_s=0.0002)
    assert (ok == ok_f).all() and (ok_s == ok[perm]).all() and (~ok).sum() == len(p_L[::997])
    assert np.isnan(fast[~ok]).all() and np.isfinite(fast[ok]).all()
    assert np.abs(fast[ok] - exact[ok]).max() < 3e-5
    assert np.abs(shuf[ok_s] - fast[perm][ok_s]).max() < 1e-9


def test_clock_offset_shifts_the_pose_time():
    traj, omega, v = _rotating_traj()
    p_L = np.array([[20.0, 0.0, 0.0]])
    t_stamp = np.array([T0 + 400_000_000])
    a, _ = georeference_points(traj, p_L, t_stamp, np.eye(4), clock_offset_s=0.05)
    b, _ = georeference_points(traj, p_L, t_stamp + 50_000_000, np.eye(4))
    c, _ = georeference_points(traj, p_L, t_stamp, np.eye(4))
    assert np.allclose(a, b, atol=1e-9)
    assert np.linalg.norm(a - c) > 0.4  # 0.05 s at 10 m/s + rotation


def test_invalid_points_become_nan_in_place():
    traj, _, _ = _rotating_traj()
    p_L = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    stamps = np.array([T0 + 1000, T0 + 2000, T0 + 5_000_000_000, T0 + 3000])
    out, valid = georeference_points(traj, p_L, stamps, np.eye(4))
    assert valid.tolist() == [True, False, False, True]
    assert np.isnan(out[1]).all() and np.isnan(out[2]).all()
    assert np.isfinite(out[[0, 3]]).all()


def test_georeferenced_array_keeps_fields_order_and_adds_t_abs():
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                   "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    arr = np.zeros(3, dt)
    arr["intensity"] = [1, 2, 3]
    arr["ring"] = [7, 8, 9]
    arr["time"] = [0.0, 0.01, 0.02]
    stamps = np.array([T0 + 123_456_789, T0 + 133_456_789, T0 + 143_456_789])
    pts = np.array([[1e5 + 0.001, 2.0, 3.0], [np.nan] * 3, [4.0, 5.0, 6.0]])
    out = georeferenced_array(arr, pts, stamps)
    assert out.dtype.names[:3] == ("x", "y", "z") and out["x"].dtype == np.float64
    assert out["x"][0] == 1e5 + 0.001  # float64: no loss in the map frame
    assert out["ring"].tolist() == [7, 8, 9] and out["time"][2] == pytest.approx(0.02)
    assert np.isnan(out["x"][1])
    assert abs(out["t_abs"][0] - (T0 + 123_456_789) * 1e-9) < 1e-6


# ------------------------------------------------------------------ frames and datum
def test_enu_at_datum_and_known_offsets():
    d = Datum(48.1351, 11.5820, 520.0)
    f = LocalFrame(d)
    assert f.to_map(48.1351, 11.5820, 520.0) == pytest.approx([0, 0, 0], abs=1e-6)
    # 0.001 deg of latitude at 48 deg: meridian arc ~ 111.2 km/deg -> ~111.2 m north
    n = f.to_map(48.1361, 11.5820, 520.0)
    assert n[1] == pytest.approx(111.2, abs=0.3) and abs(n[0]) < 1e-6
    # 0.001 deg of longitude: 111.32 km * cos(lat) ~ 74.4 m east
    e = f.to_map(48.1351, 11.5830, 520.0)
    assert e[0] == pytest.approx(74.4, abs=0.3) and abs(e[1]) < 0.01
    lat, lon, h = f.from_map(np.array([[120.0, -45.0, 3.0]]))
    back = f.to_map(lat, lon, h)
    assert back[0] == pytest.approx([120.0, -45.0, 3.0], abs=1e-6)


def test_utm_zone_and_frame_conversion():
    assert utm_epsg_for(48.1351, 11.5820) == 32632
    assert utm_epsg_for(-33.9, 18.4) == 32734
    assert utm_epsg_for(42.376, -71.147) == 32619
    d = Datum(48.1351, 11.5820, 520.0)
    enu = LocalFrame(d)
    utm = LocalFrame(d, "utm")
    assert utm.epsg == 32632
    p_utm = utm.convert_to(enu, utm.to_map(48.1351, 11.5820, 520.0))
    assert p_utm == pytest.approx([0, 0, 0], abs=1e-6)
    # two ENU frames at different datums: the same WGS84 point
    other = LocalFrame(Datum(48.1361, 11.5830, 500.0))
    x = np.array([[10.0, 20.0, 1.0]])
    y = enu.convert_to(other, x)
    assert np.allclose(other.convert_to(enu, y), x, atol=1e-6)
    assert np.linalg.norm(y - x) > 100


def test_frame_description_round_trip():
    f = LocalFrame(Datum(42.376, -71.147, 7.3), "utm")
    g = LocalFrame.parse_header_line("# map_frame: " + f.header_line())
    assert g == f and g.epsg == 32619


# ------------------------------------------------------------------ config
def test_config_validation_and_calibration_yaml(tmp_path):
    with pytest.raises(ValueError):
        GeoreferenceConfig(map_projection="lambert")
    with pytest.raises(ValueError):
        GeoreferenceConfig(datum_lat_deg=48.0)
    with pytest.raises(ValueError):
        CalibrationConfig(lever_arm_m=[1.0, 2.0])
    p = tmp_path / "cal.yaml"
    p.write_text("lever_arm_m: [0.45, -0.20, 0.75]\nboresight_rpy_deg: [0.3, -0.2, 0.4]\n"
                 "gnss_lever_arm_m: [-0.3, 0.1, 1.1]\nlidar_clock_offset_s: 0.001\n"
                 "odom_scale: 1.01\n")
    c = load_calibration_yaml(p)
    assert c.lever_arm_m == [0.45, -0.20, 0.75] and c.odom_scale == 1.01
    cfg = GeoreferenceConfig(calibration_file=str(p))
    assert cfg.effective_calibration() == c
    assert math.isnan(GeoreferenceConfig().datum_lat_deg)
