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
