"""Mapper: GNSS-anchored scan-to-map registration, LiDAR odometry, outages, degeneracy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_registration.mapping import MapBuildingConfig, Mapper
from lidar_registration.mapping_synthetic import (
    cast_scan,
    corridor_scene,
    mesh_to_scene,
    street_scene,
)
from lidar_registration.se3 import invert_T, make_T

# a converged GNSS/INS: SPS position, 0.1 deg attitude (below start_attitude_sigma_deg)
SPS_COV = np.diag([1.5**2, 1.5**2, 0.8**2] + [np.deg2rad(0.1) ** 2] * 3)
LOST_COV = np.diag([50.0**2] * 3 + [1e-2] * 3)


@pytest.fixture(scope="module")
def street():
    return mesh_to_scene(street_scene(length_m=160.0, seed=2))


def _truth(i, v=1.0):
    """Truth T_map_base: a gentle weave along the street, ``v`` metres per scan."""
    x = 10.0 + v * i
    return make_T(Rotation.from_euler("z", 0.03 * np.sin(x / 15.0)),
                  [x, 0.8 * np.sin(x / 25.0), 1.8])


def _gm_bias(n, sigma, tau_scans, rng):
    """Gauss-Markov (correlated) position error, like SPS GNSS."""
    a = np.exp(-1.0 / tau_scans)
    b = np.zeros((n, 3))
    b[0] = rng.normal(0, sigma, 3)
    for i in range(1, n):
        b[i] = a * b[i - 1] + np.sqrt(1 - a * a) * sigma * rng.normal(size=3)
    return b


def _rel_step_errors(T_est, T_true):
    """Per-scan relative translation errors of a trajectory (consistency)."""
    out = []
    for k in range(1, len(T_est)):
        D_est = invert_T(T_est[k - 1]) @ T_est[k]
        D_true = invert_T(T_true[k - 1]) @ T_true[k]
        out.append(np.linalg.norm((invert_T(D_true) @ D_est)[:3, 3]))
    return np.array(out)


def test_sps_noise_is_removed_from_relative_geometry(street):
    rng = np.random.default_rng(0)
    n = 50
    bias = _gm_bias(n, 1.2, 30.0, rng) + rng.normal(0, 0.1, (n, 3))
    mapper = Mapper()
    T_true, T_prior, T_mapped = [], [], []
    for i in range(n):
        T = _truth(i)
        Tn = T.copy()
        Tn[:3, 3] += bias[i]
        scan = cast_scan(street, T, rng=rng)
        rec = mapper.process(i * 100_000_000, scan @ Tn[:3, :3].T + Tn[:3, 3], Tn, SPS_COV)
        T_true.append(T)
        T_prior.append(Tn)
        T_mapped.append(rec.T_map_base)
    assert sum(r.accepted for r in mapper.records) == n - 1
    raw = _rel_step_errors(T_prior, T_true)
    mapped = _rel_step_errors(T_mapped, T_true)
    assert np.sqrt(np.mean(mapped**2)) < 0.03
    assert np.sqrt(np.mean(mapped**2)) < np.sqrt(np.mean(raw**2)) / 3
    # the map is internally consistent: the offset to truth barely changes over the drive
    off = np.array([Tm[:3, 3] - Tt[:3, 3] for Tm, Tt in zip(T_mapped, T_true)])
    assert np.ptp(off[:, :2], axis=0).max() < 0.25
    assert np.ptp(bias[:, :2], axis=0).max() > 0.5  # while the GNSS error wandered
    s = mapper.summary()
    assert s["modes"]["gnss"] == n - 1 and s["map_points"] > 0


def test_gnss_free_lidar_odometry_drift_below_one_percent(street):
    rng = np.random.default_rng(1)
    n = 60
    mapper = Mapper()
    T0 = _truth(0)
    for i in range(n):
        rec = mapper.process(i * 100_000_000, cast_scan(street, _truth(i), rng=rng))
    # no prior: poses are relative to the first scan
    T_rel_true = invert_T(T0) @ _truth(n - 1)
    err = np.linalg.norm(rec.T_map_base[:3, 3] - T_rel_true[:3, 3])
    assert err / 59.0 < 0.01
    assert mapper.records[-1].mode == "lidar_odometry"


def test_outage_reanchors_without_tearing_and_reports_drift(street):
    rng = np.random.default_rng(2)
    n = 90
    cfg = MapBuildingConfig(reanchor_step_m=0.05)
    mapper = Mapper(cfg)
    rtk = np.diag([0.03**2] * 3 + [1e-5] * 3)
    steps = []
    for i in range(n):
        T = _truth(i)
        Tn = T.copy()
        outage = 20 <= i < 50
        if outage:  # INS dead reckoning drifting 4 cm per scan along x and y
            Tn[:3, 3] += [0.04 * (i - 19), 0.03 * (i - 19), 0.0]
        rec = mapper.process(i * 100_000_000,
                             cast_scan(street, T, rng=rng) @ Tn[:3, :3].T + Tn[:3, 3],
                             Tn, LOST_COV if outage else rtk)
        steps.append(rec)
        if outage:
            assert rec.mode == "lidar_odometry"
            # LiDAR odometry holds the pose although the prior drifts
            assert np.linalg.norm(rec.T_map_base[:3, 3] - T[:3, 3]) < 0.3
    assert len(mapper.outages) == 1
    o = mapper.outages[0]
    assert o.end_ns == 50 * 100_000_000 and o.distance_m == pytest.approx(30.0, abs=1.5)
    assert o.drift_percent is not None and o.drift_percent < 1.0
    # the GNSS pull never moves the map more than the rate limit per scan
    assert max(r.anchor_step_m for r in steps) <= cfg.reanchor_step_m + 1e-9
    final = np.linalg.norm(steps[-1].T_map_base[:3, 3] - _truth(n - 1)[:3, 3])
    assert final < 0.1


def test_correction_is_bounded_by_the_gnss_covariance(street, caplog):
    rng = np.random.default_rng(3)
    mapper = Mapper(MapBuildingConfig(max_correction_sigma=3.0, reanchor_step_m=0.2))
    rtk = np.diag([0.02**2] * 3 + [1e-5] * 3)
    caplog.set_level("WARNING", logger="lidar_registration.mapping")
    for i in range(40):
        T = _truth(i)
        Tn = T.copy()
        if i >= 10:  # the prior jumps by 1 m and stays there, "RTK" says it is good
            Tn[:3, 3] += [0.0, 1.0, 0.0]
        rec = mapper.process(i * 100_000_000,
                             cast_scan(street, T, rng=rng) @ Tn[:3, :3].T + Tn[:3, 3],
                             Tn, rtk)
    # a run of clamped scans is said twice (its first scan, then the run), not per scan
    mapper.close()
    said = [r.getMessage() for r in caplog.records if "disagreement" in r.getMessage()]
    runs = [k for k in range(1, 40) if mapper.records[k].gated
            and not mapper.records[k - 1].gated]
    n_gated = sum(r.gated for r in mapper.records)
    assert mapper.summary()["gated_scans"] == n_gated > 0
    assert len(runs) + mapper.records[0].gated <= len(said) <= 2 * len(runs) + 2
    # the map follows the (confident) GNSS: the correction stays within the 3-sigma gate
    # of the GNSS covariance plus the mapper's drift covariance (a few cm), not the 1 m
    # the old map would ask for
    sigma = np.sqrt(0.02**2 + mapper.P[4, 4])
    assert sigma < 0.08
    assert any(r.gated for r in mapper.records)
    assert rec.correction_m <= 3.0 * sigma * np.sqrt(3) + 1e-6
    assert abs(rec.T_map_base[1, 3] - Tn[1, 3]) < 3.0 * sigma * np.sqrt(3) + 1e-6


def test_clamped_scans_in_a_row_are_said_once_then_as_one_run(caplog):
    mapper = Mapper(MapBuildingConfig())
    caplog.set_level("WARNING", logger="lidar_registration.mapping")
    for k, sigma in enumerate([None, 5.0, 6.5, 7.25, None, None, 8.0, None, 4.5, 4.75]):
        mapper._log_gate(k * 100_000_000, sigma, 4.0)
    mapper.close()  # a run still open at the end is said too
    said = [r.getMessage() for r in caplog.records]
    assert said == [
        "map/GNSS disagreement 5.0 sigma: correction clamped to the 4-sigma gate",
        "map/GNSS disagreement: 3 scans in a row clamped to the 4-sigma gate over 0.2 s "
        "(up to 7.2 sigma)",
        "map/GNSS disagreement 8.0 sigma: correction clamped to the 4-sigma gate",
        "map/GNSS disagreement 4.5 sigma: correction clamped to the 4-sigma gate",
        "map/GNSS disagreement: 2 scans in a row clamped to the 4-sigma gate over 0.1 s "
        "(up to 4.8 sigma)",
    ]


def test_corridor_degeneracy_keeps_the_prior_along_the_axis():
    rng = np.random.default_rng(4)
    scene = mesh_to_scene(corridor_scene())
    mapper = Mapper()
    cov = np.diag([0.05**2] * 3 + [1e-5] * 3)
    for i in range(25):
        T = make_T(Rotation.identity(), [50.0 + i, 0.0, 1.5])
        Tn = T.copy()
        Tn[:3, 3] += [0.02 * np.sin(i), 0.0, 0.0]
        rec = mapper.process(i * 100_000_000,
                             cast_scan(scene, T, rng=rng) @ Tn[:3, :3].T + Tn[:3, 3], Tn,
                             cov)
        if i > 0:
            assert rec.degenerate
            # along the axis nothing constrains ICP: the estimate stays near the prior
            assert abs(rec.T_map_base[0, 3] - Tn[0, 3]) < 0.1
    assert mapper.summary()["degenerate_scans"] == 24


def test_nan_points_and_empty_scans_are_handled(street):
    mapper = Mapper()
    T = _truth(0)
    pts = cast_scan(street, T, rng=np.random.default_rng(5)) + T[:3, 3]
    pts[::3] = np.nan
    rec = mapper.process(0, pts, T, SPS_COV)
    assert rec.n_points == np.isfinite(pts).all(axis=1).sum()
    rec2 = mapper.process(100_000_000, np.full((10, 3), np.nan), T, SPS_COV)
    assert rec2.n_points == 0 and not rec2.accepted


def test_planar_map_hook_runs_on_keyframes(street):
    planes = pytest.importorskip("lidar_registration.planes")
    cfg = MapBuildingConfig(planes=planes.PlanarMapConfig(enabled=True))
    mapper = Mapper(cfg)
    rng = np.random.default_rng(6)
    for i in range(4):
        T = _truth(2 * i)
        mapper.process(i * 100_000_000, cast_scan(street, T, rng=rng) @ T[:3, :3].T + T[:3, 3],
                       T, SPS_COV)
    assert mapper.planar_map is not None
    assert len(mapper.planar_map.planes) > 0
    assert "planes" in mapper.planar_map.to_json()


def test_config_validation():
    with pytest.raises(ValueError):
        MapBuildingConfig(outage_prior="imu")
    with pytest.raises(ValueError):
        MapBuildingConfig(min_range_m=10.0, max_range_m=5.0)
    with pytest.raises(ValueError):
        MapBuildingConfig(min_fitness=2.0)
    with pytest.raises(ValueError):
        MapBuildingConfig(start_max_wait_s=-1.0)
    with pytest.raises(ValueError):
        MapBuildingConfig(start_attitude_sigma_deg=0.0)


def test_attitude_correction_is_bounded_by_the_ins_covariance(street):
    """A confident GNSS/INS prior whose yaw jumps by 1 deg: the map follows the prior in
    attitude too (6-DoF gate), within a few sigma of the INS attitude covariance."""
    rng = np.random.default_rng(4)
    mapper = Mapper(MapBuildingConfig(max_correction_sigma=3.0))
    sig_att = np.deg2rad(0.05)
    rtk = np.diag([0.02**2] * 3 + [sig_att**2] * 3)
    for i in range(30):
        T = _truth(i)
        Tn = T.copy()
        if i >= 10:  # the prior's heading jumps by 1 deg about the vehicle
            Tn[:3, :3] = Rotation.from_euler("z", 1.0, degrees=True).as_matrix() @ T[:3, :3]
        rec = mapper.process(i * 100_000_000,
                             cast_scan(street, T, rng=rng) @ Tn[:3, :3].T + Tn[:3, 3],
                             Tn, rtk)
    # ICP alone would bring the heading back by the full 1 deg (the map's first scans);
    # the gate keeps |C| within 3 sigma of (INS + drift) covariance
    sigma_deg = np.rad2deg(np.sqrt(sig_att**2 + mapper.P[2, 2]))
    assert any(r.gated for r in mapper.records[10:])
    assert rec.correction_deg <= 3.0 * sigma_deg * np.sqrt(3) + 1e-6
    assert rec.correction_deg < 0.5


def test_map_waits_for_the_ins_attitude_to_converge(street):
    """An aligning GNSS/INS (heading degrees off, sigma shrinking): the map starts only
    once the attitude sigma is below start_attitude_sigma_deg, from that pose; the
    scans before are 'waiting' (not mapped, the prior passed through)."""
    rng = np.random.default_rng(7)
    mapper = Mapper(MapBuildingConfig(start_attitude_sigma_deg=0.3))
    n = 30
    for i in range(n):
        T = _truth(i)
        Tn = T.copy()
        # heading error decaying from 5 deg; its sigma from 3 deg to 0.1 deg
        err_deg, sig_deg = 5.0 * np.exp(-i / 3.0), max(3.0 * np.exp(-i / 3.0), 0.1)
        Tn[:3, :3] = Rotation.from_euler("z", err_deg, degrees=True).as_matrix() @ T[:3, :3]
        cov = np.diag([0.5**2] * 3 + [np.deg2rad(sig_deg) ** 2] * 3)
        rec = mapper.process(i * 100_000_000,
                             cast_scan(street, T, rng=rng) @ Tn[:3, :3].T + Tn[:3, 3], Tn,
                             cov)
        if sig_deg > 0.3:
            assert rec.mode == "waiting" and not rec.accepted
            np.testing.assert_allclose(rec.T_map_base, Tn)
            # the published covariance is the prior's while waiting
            assert mapper.covariance_ros()[5, 5] == pytest.approx(np.deg2rad(sig_deg) ** 2)
    waiting = [r for r in mapper.records if r.mode == "waiting"]
    assert len(waiting) == 7  # 3 exp(-i / 3) <= 0.3 from i = 7
    assert mapper.summary()["modes"]["waiting"] == len(waiting)
    # started near-aligned (0.5 deg off, not 5): no gate hits, the map keeps that heading
    assert not any(r.gated for r in mapper.records)
    dR = Rotation.from_matrix(_truth(n - 1)[:3, :3].T @ rec.T_map_base[:3, :3])
    assert np.rad2deg(dR.magnitude()) < 0.6


def test_map_starts_anyway_after_the_maximum_wait(street):
    rng = np.random.default_rng(8)
    mapper = Mapper(MapBuildingConfig(start_max_wait_s=0.5))
    cov = np.diag([0.5**2] * 3 + [np.deg2rad(2.0) ** 2] * 3)  # never converges
    for i in range(10):
        T = _truth(i)
        mapper.process(i * 100_000_000, cast_scan(street, T, rng=rng) @ T[:3, :3].T
                       + T[:3, 3], T, cov)
    modes = [r.mode for r in mapper.records]
    assert modes[:5] == ["waiting"] * 5 and "waiting" not in modes[5:]
    # the map frame inherits the start prior's attitude uncertainty
    assert np.sqrt(mapper.P[2, 2]) > np.deg2rad(1.0)


def test_rigid_apply_and_rotation_vector_match_the_direct_forms():
    """The blocked transform of a scan (more points than one block) and the quaternion
    path of ``_vec`` give what ``p @ R.T + t`` and ``Rotation.as_rotvec`` give."""
    from lidar_registration.mapping import _BLAS_SERIAL_MNK, _rigid_apply, _vec

    rng = np.random.default_rng(4)
    R = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    t = np.array([431_000.5, 5_400_000.25, 512.0])
    for n in (0, 7, _BLAS_SERIAL_MNK // 9 * 3 + 11):
        p = rng.normal(0, 50, (n, 3))
        out = _rigid_apply(R, t, p)
        assert out.shape == (n, 3)
        assert np.allclose(out, p @ R.T + t, rtol=0, atol=1e-8)
    for rv in ([0, 0, 0], [1e-9, 0, 0], [0.01, -0.02, 0.03], [0, 3.0, 0.5]):
        T = make_T(Rotation.from_rotvec(rv), [1.0, 2.0, 3.0])
        v = _vec(T)
        assert np.allclose(v[:3], Rotation.from_matrix(T[:3, :3]).as_rotvec(), atol=1e-12)
        assert np.allclose(v[3:], [1.0, 2.0, 3.0])


def test_centred_range_filter_equals_the_row_wise_form():
    """``_centred_in_range`` (the scan centred on the sensor and range-filtered on
    coordinate rows) keeps the points of ``(p - p0)`` whose range is within the limits,
    the limits included, C-ordered, for C- and F-ordered input (the node passes the
    transpose of a (3, N) array); the same array as the (N, 3) einsum form it replaces."""
    from lidar_registration.mapping import _centred_in_range

    rng = np.random.default_rng(5)
    p0 = np.array([431_000.25, 5_400_000.5, 212.0])
    d = rng.normal(0, 40, (5000, 3))
    d[:4] = [[2.0, 0, 0], [0, -80.0, 0], [0, 0, 1.999], [80.001, 0, 0]]  # at / past limits
    pts = d + p0
    ref_src = pts - p0
    rng2 = np.einsum("ij,ij->i", ref_src, ref_src)
    ref = ref_src[(rng2 >= 4.0) & (rng2 <= 6400.0)]
    for arr in (pts, np.asfortranarray(pts), np.ascontiguousarray(pts.T).T):
        out = _centred_in_range(arr, p0, 2.0, 80.0)
        assert out.flags["C_CONTIGUOUS"] and out.shape == ref.shape
        assert np.array_equal(out, ref)
        assert np.array_equal(out[:2], ref_src[:2])  # both limits are kept
    allin = _centred_in_range(p0 + [[3.0, 0, 0], [0, 4.0, 0]], p0, 2.0, 80.0)
    assert np.array_equal(allin, [[3.0, 0, 0], [0, 4.0, 0]])  # nothing dropped: a copy
    assert _centred_in_range(np.zeros((0, 3)), p0, 2.0, 80.0).shape == (0, 3)


def test_rotation_of_a_matrix_is_scipys():
    """``_rotation_of`` skips scipy's validity checks only for matrices that pass them:
    bit for bit the quaternion of ``Rotation.from_matrix``, also for products of many
    rotations, a matrix that scipy orthogonalises first, and a reflection (refused)."""
    from lidar_registration.mapping import _rotation_of

    rng = np.random.default_rng(9)
    for _ in range(300):
        R = np.eye(3)
        for _ in range(rng.integers(1, 30)):
            R = R @ Rotation.from_rotvec(rng.normal(size=3) * rng.choice([1e-6, 1e-2, 1.0])
                                         ).as_matrix()
        assert np.array_equal(_rotation_of(R).as_quat(), Rotation.from_matrix(R).as_quat())
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix() * (1 + 1e-9)  # scipy's SVD path
    assert np.array_equal(_rotation_of(R).as_quat(), Rotation.from_matrix(R).as_quat())
    with pytest.raises(ValueError):
        _rotation_of(np.diag([1.0, 1.0, -1.0]))
