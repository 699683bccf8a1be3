"""Two passes of a street with a known offset: align recovers it with no initial guess."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import planar_scenes as ps  # noqa: E402

from lidar_registration.features import AlignConfig, align_clouds  # noqa: E402


def _rigid(rpy_deg, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def _errors(T_est, T_true):
    E = np.linalg.inv(T_true) @ T_est
    return np.linalg.norm(E[:3, 3]), np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude())


@pytest.fixture(scope="module")
def two_passes():
    """Pass A drives the right lane, pass B the left lane (other noise); B is then moved
    by the inverse of a known T so that T_target_source = T (target A, source B)."""
    scene = ps.urban(length=100.0, end_walls=True)
    a = ps.drive(scene, [5, -2, 0], [95, -2, 0], 3.0, rng=np.random.default_rng(1))
    b = ps.drive(scene, [6, 2, 0], [94, 2, 0], 3.0, rng=np.random.default_rng(2))
    A = np.vstack([p for p, _ in a])
    B = np.vstack([p for p, _ in b])
    T = _rigid([0.4, -0.3, 3.0], [2.0, -1.2, 0.25])
    B_src = (B - T[:3, 3]) @ T[:3, :3]
    return A, B_src, T


def test_two_passes_known_offset_recovered(two_passes):
    A, B_src, T = two_passes
    res = align_clouds(B_src, A, AlignConfig(fix_scale=True))
    dt, dr = _errors(res.T_target_source, T)
    assert dt <= 0.02 and dr <= 0.05, (dt, dr)
    # the coarse stage alone is not that good: the conjugate features did the work
    ct, cr = _errors(res.T_coarse, T)
    assert ct > dt and cr > dr
    assert np.isfinite(res.q_a) and np.isfinite(res.q_r)
    assert res.q_a < 0.05 and res.q_r < np.deg2rad(0.1)
    assert res.regime == "consistent"
    assert res.n_planes >= 6


def test_wrong_transform_has_poor_quality(two_passes):
    """q_a / q_r of a deliberately wrong solution are much worse than of the fit."""
    from lidar_registration.features import conjugate_features, extract_planes, match_planes
    from lidar_registration.quality import registration_quality

    A, B_src, T = two_passes
    cfg = AlignConfig()
    planes_s, planes_t = extract_planes(B_src, cfg), extract_planes(A, cfg)
    m = match_planes(planes_s, planes_t, T, 2.0, 0.3)
    f, pts = conjugate_features(planes_s, planes_t, m, cfg)
    good = registration_quality(f, T, plane_points_source=pts)
    bad = registration_quality(f, T @ _rigid([0, 0, 1.0], [0.3, 0, 0]), plane_points_source=pts)
    assert bad.q_a > 3 * good.q_a and bad.q_r > 10 * good.q_r


def test_cli_align_ply_las_json(tmp_path, two_passes):
    import laspy
    import open3d as o3d

    A, B_src, T = two_passes
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(B_src)
    o3d.io.write_point_cloud(str(tmp_path / "source.ply"), pc)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.0005] * 3
    header.offsets = A.min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = A[:, 0], A[:, 1], A[:, 2]
    las.write(str(tmp_path / "target.las"))
    out = subprocess.run(
        [sys.executable, "-m", "lidar_registration.cli", "align", str(tmp_path / "source.ply"),
         str(tmp_path / "target.las"), "--json", "--fix-scale"],
        capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    dt, dr = _errors(np.array(doc["T_target_source"]), T)
    assert dt <= 0.02 and dr <= 0.05
    assert {"q_a", "q_r", "regime"} <= set(doc)
    bad = subprocess.run(
        [sys.executable, "-m", "lidar_registration.cli", "align", str(tmp_path / "nope.ply"),
         str(tmp_path / "target.las")], capture_output=True, text=True, timeout=60, check=False)
    assert bad.returncode == 2 and "no such file" in bad.stderr


def test_plane_closed_form_initialises_icp_under_a_poor_prior():
    """A scan 10 deg / 3 m off its true pose in a street with end walls: ICP from that prior
    converges to a wrong pose; the conjugate-plane closed form (plane triples + weighted
    closed form, no guess) lands close enough that ICP converges to the truth, and
    ``coarse_register`` uses it."""
    from lidar_registration.features import plane_initialiser
    from lidar_registration.registration import (
        RegistrationConfig,
        RegistrationTarget,
        coarse_register,
        downsample,
        icp,
    )

    scene = ps.urban(length=100.0, end_walls=True)
    rng = np.random.default_rng(3)
    centre = np.array([35.0, -2.0, 0.0])
    local_map = np.vstack([p for p, _ in ps.drive(scene, [10, -2, 0], [60, -2, 0], 2.0,
                                                  rng=rng)]) - centre
    sensor = np.array([36.0, -2.0, 1.5])
    scan = ps.cast(scene, sensor, rng=rng) - sensor                   # sensor frame
    T_true = np.eye(4)
    T_true[:3, 3] = sensor - centre                                   # local-map frame
    T_prior = T_true @ _rigid([0.0, 0.0, 10.0], [2.5, -1.5, 0.3])
    cfg = RegistrationConfig()
    target = RegistrationTarget(downsample(local_map, 0.6), cfg)
    from_prior = icp(scan, target, T_prior, cfg)
    dt, dr = _errors(from_prior.T, T_true)
    assert dt > 1.0 or dr > 3.0, (dt, dr)                             # ICP alone fails
    T0, inliers, n_planes = plane_initialiser(scan, local_map)
    dt0, dr0 = _errors(T0, T_true)
    assert dt0 < 0.5 and dr0 < 1.0 and n_planes >= 4, (dt0, dr0, n_planes)
    refined = icp(scan, target, T0, cfg)
    dt1, dr1 = _errors(refined.T, T_true)
    assert dt1 < 0.05 and dr1 < 0.1, (dt1, dr1)
    coarse = coarse_register(scan, local_map, cfg)
    dtc, drc = _errors(coarse.T, T_true)
    assert dtc < 0.05 and drc < 0.1, (dtc, drc)


def test_plane_initialiser_without_planes_returns_the_prior():
    from lidar_registration.features import plane_initialiser

    rng = np.random.default_rng(0)
    blob = rng.normal(size=(2000, 3))
    T_prior = _rigid([0, 0, 5], [1, 2, 3])
    T, score, n = plane_initialiser(blob, blob + 0.1, T_prior=T_prior)
    assert np.allclose(T, T_prior) and score == 0.0 and n == 0


@pytest.fixture(scope="module")
def street_with_poles():
    """Ground + parallel façades only (planes leave the along-street offset free) plus
    posts along the kerbs: only the point groups fix the translation along the street."""
    scene = ps.urban(length=100.0, end_walls=False)
    for k, x in enumerate(np.arange(8.0, 95.0, 13.0)):
        scene += ps.pole(x + 3 * (k % 2), 6.5 if k % 2 else -6.5, 4.0 + k % 3)
    a = ps.drive(scene, [5, -2, 0], [95, -2, 0], 3.0, rng=np.random.default_rng(1))
    b = ps.drive(scene, [6, 2, 0], [94, 2, 0], 3.0, rng=np.random.default_rng(2))
    A = np.vstack([p for p, _ in a])
    B = np.vstack([p for p, _ in b])
    T = _rigid([0.4, -0.3, 3.0], [2.0, -1.2, 0.25])
    return A, (B - T[:3, 3]) @ T[:3, :3], T


def test_point_groups_fix_what_planes_leave_free(street_with_poles):
    from lidar_registration.features import extract_planes, extract_point_groups
    from lidar_registration.similarity import SimilarityError

    A, B_src, T = street_with_poles
    groups = extract_point_groups(A, extract_planes(A))
    assert sum(g.linear for g in groups) >= 5
    for g in groups:
        if g.linear:                      # the posts are vertical: major eigenvector ~ z
            assert abs(g.axes[2, 0]) > 0.99
    res = align_clouds(B_src, A, AlignConfig(fix_scale=True))
    dt, dr = _errors(res.T_target_source, T)
    assert res.n_groups >= 4 and dt <= 0.03 and dr <= 0.05, (res.n_groups, dt, dr)
    with pytest.raises(SimilarityError):  # planes alone: the along-street offset is free
        align_clouds(B_src, A, AlignConfig(fix_scale=True, use_groups=False))
