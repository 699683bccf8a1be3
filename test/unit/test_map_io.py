"""Map products: LAS 1.4 reads back with its CRS and the same points; PLY/PCD round trip."""

from __future__ import annotations

import laspy
import numpy as np
import pyproj
import pytest

from lidar_registration.map_io import MapCRS, read_cloud, read_las, save_las, save_map


@pytest.fixture
def points():
    return np.random.default_rng(0).uniform(-200, 200, (5000, 3))


def test_las_local_enu_reads_back_with_crs_and_points(tmp_path, points):
    crs = MapCRS(origin_lat_deg=48.137, origin_lon_deg=11.575, origin_h_m=519.5)
    names = save_map(tmp_path, points, crs)
    assert set(names.values()) == {"map.las", "map.ply", "map.pcd"}
    las = laspy.read(str(tmp_path / "map.las"))
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    pts, parsed, meta = read_las(tmp_path / "map.las")
    assert len(pts) == len(points)
    np.testing.assert_allclose(pts, points, atol=0.0006)  # 1 mm LAS scale
    assert parsed is not None
    # the parsed WKT is a WGS84 topocentric CRS whose origin is the ENU origin
    ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    X = ecef.transform(11.575, 48.137, 519.5)
    assert "World Geodetic System 1984" in parsed.datum.name
    np.testing.assert_allclose([p.value for p in parsed.coordinate_operation.params], X,
                               atol=1e-3)
    # 100 m east of the origin is ~0.0013 deg of longitude east at this latitude
    llh = crs.enu_to_geodetic(np.array([[100.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(llh[1], [11.575, 48.137, 519.5], atol=1e-9)
    dlon = np.deg2rad(llh[0, 0] - 11.575) * 6388e3 * np.cos(np.deg2rad(48.137))
    assert abs(dlon - 100.0) < 0.5
    assert meta["frame"] == "local_enu" and meta["origin"]["lat_deg"] == 48.137


def test_las_utm_epsg_and_ply_pcd_keep_utm_precision(tmp_path, points):
    utm = points + [690000.0, 5330000.0, 500.0]
    save_map(tmp_path, utm, MapCRS(epsg=32632))
    pts, parsed, meta = read_las(tmp_path / "map.las")
    assert parsed.to_epsg() == 32632 and meta == {"frame": "epsg", "epsg": 32632}
    np.testing.assert_allclose(pts, utm, atol=0.0006)
    for name in ("map.ply", "map.pcd"):
        np.testing.assert_array_equal(read_cloud(tmp_path / name), utm)


def test_nan_points_are_not_written(tmp_path):
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [4.0, 5.0, 6.0]])
    save_las(tmp_path / "a.las", pts, MapCRS(epsg=32633))
    out, _, _ = read_las(tmp_path / "a.las")
    np.testing.assert_allclose(out, pts[[0, 2]], atol=1e-3)
