"""Map products: PCD and PLY (open3d), LAS 1.4 (laspy) carrying the CRS; read back.

CRS of the ``map`` frame, one of:

- UTM: ``MapCRS(epsg=32632)`` (any EPSG code): written as the LAS 1.4 OGC WKT VLR.
- local ENU: ``MapCRS(origin_lat_deg=.., origin_lon_deg=.., origin_h_m=..)``, the
  East-North-Up tangent plane at that WGS84 origin (ellipsoidal height). Written as
  the WKT of the PROJ ``+proj=topocentric +lat_0 +lon_0 +h_0 +datum=WGS84`` CRS (a
  projected CRS whose base is WGS84 geocentric: x = east, y = north, z = up, metres),
  plus a small JSON VLR (user id ``lidar_reg_map``, record 1) that repeats the
  origin so a reader without PROJ can still place the map.

LAS coordinates are stored with a 1 mm scale and an offset at the map's minimum
corner (so UTM-sized numbers keep mm resolution).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
import open3d as o3d
import pyproj

__all__ = ["MapCRS", "save_pcd", "save_ply", "save_las", "read_las", "read_cloud",
           "save_map"]

_log = logging.getLogger(__name__)
_VLR_USER = "lidar_reg_map"  # LAS user ids are at most 16 bytes


@dataclass(frozen=True)
class MapCRS:
    """The coordinate reference system of the ``map`` frame (EPSG, or local ENU)."""

    epsg: int = 0  # 0: local ENU at the origin below
    origin_lat_deg: float = 0.0
    origin_lon_deg: float = 0.0
    origin_h_m: float = 0.0

    @property
    def is_local_enu(self) -> bool:
        """True for a local ENU frame (no EPSG code)."""
        return self.epsg == 0

    def to_pyproj(self) -> pyproj.CRS:
        """The pyproj CRS (EPSG code, or the topocentric ENU CRS at the origin)."""
        if not self.is_local_enu:
            return pyproj.CRS.from_epsg(self.epsg)
        X = self.origin_ecef()
        return pyproj.CRS(f"+proj=topocentric +X_0={X[0]!r} +Y_0={X[1]!r} +Z_0={X[2]!r} "
                          "+datum=WGS84 +units=m")

    def origin_ecef(self) -> tuple[float, float, float]:
        """WGS84 geocentric (EPSG:4978) coordinates of the ENU origin."""
        to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
        return tuple(float(v) for v in to_ecef.transform(
            self.origin_lon_deg, self.origin_lat_deg, self.origin_h_m))

    def enu_to_geodetic(self, points_enu: np.ndarray) -> np.ndarray:
        """(N, 3) ENU -> (N, 3) lon, lat (deg), ellipsoidal h (m) (PROJ pipeline)."""
        X = self.origin_ecef()
        pipe = pyproj.Transformer.from_pipeline(
            "+proj=pipeline +step +inv +proj=topocentric "
            f"+X_0={X[0]!r} +Y_0={X[1]!r} +Z_0={X[2]!r} +ellps=WGS84 "
            "+step +inv +proj=cart +ellps=WGS84 +step +proj=unitconvert +xy_in=rad "
            "+xy_out=deg")
        p = np.asarray(points_enu, float).reshape(-1, 3)
        return np.column_stack(pipe.transform(p[:, 0], p[:, 1], p[:, 2]))

    def to_json(self) -> dict:
        """A JSON description (what the custom VLR carries)."""
        if not self.is_local_enu:
            return {"frame": "epsg", "epsg": self.epsg}
        return {"frame": "local_enu", "datum": "WGS84",
                "origin": {"lat_deg": self.origin_lat_deg, "lon_deg": self.origin_lon_deg,
                           "h_m": self.origin_h_m}}


def _o3d_cloud(points: np.ndarray, intensity: np.ndarray | None):
    """A tensor point cloud with float64 positions (so UTM coordinates keep precision)."""
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points),
                                                   o3d.core.float64))
    if intensity is not None and len(intensity) == len(points):
        pc.point.intensity = o3d.core.Tensor(
            np.asarray(intensity, np.float32).reshape(-1, 1))
    return pc


def _save_o3d(path: Path, points: np.ndarray, intensity: np.ndarray | None) -> Path:
    """Write finite points (+ intensity) with open3d's tensor API; the format follows the
    file extension (binary PCD / PLY, float64 xyz)."""
    path = Path(path)
    pts = np.asarray(points, float).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    o3d.t.io.write_point_cloud(str(path), _o3d_cloud(
        pts[ok], None if intensity is None else np.asarray(intensity)[ok]))
    return path


def save_pcd(path: Path, points: np.ndarray, intensity: np.ndarray | None = None) -> Path:
    """Write a binary PCD (open3d tensor API, float64 xyz)."""
    return _save_o3d(path, points, intensity)


def save_ply(path: Path, points: np.ndarray, intensity: np.ndarray | None = None) -> Path:
    """Write a binary PLY (open3d tensor API, float64 xyz)."""
    return _save_o3d(path, points, intensity)


def read_cloud(path: Path) -> np.ndarray:
    """Points of a PCD / PLY file (open3d), (N, 3) float64."""
    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point:
        return np.empty((0, 3))
    return pc.point.positions.numpy().astype(float)


def save_las(path: Path, points: np.ndarray, crs: MapCRS,
             intensity: np.ndarray | None = None,
             classification: np.ndarray | None = None) -> Path:
    """Write LAS 1.4 (point format 6) with the CRS as an OGC WKT VLR (+ JSON VLR)."""
    path = Path(path)
    pts = np.asarray(points, float).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    pts = pts[ok]
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    header.add_crs(crs.to_pyproj())
    header.vlrs.append(laspy.VLR(user_id=_VLR_USER, record_id=1,
                                 description="map frame CRS",
                                 record_data=json.dumps(crs.to_json()).encode()))
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is not None:
        v = np.asarray(intensity, float)[ok]
        las.intensity = np.clip(v, 0, 65535).astype(np.uint16)
    if classification is not None:
        las.classification = np.asarray(classification, np.uint8)[ok]
    las.write(str(path))
    return path


def read_las(path: Path) -> tuple[np.ndarray, pyproj.CRS | None, dict | None]:
    """Read a LAS file: (points (N, 3) float64, pyproj CRS or None, JSON VLR or None)."""
    las = laspy.read(str(path))
    pts = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    crs = las.header.parse_crs()
    meta = None
    for vlr in las.header.vlrs:
        if vlr.user_id == _VLR_USER and vlr.record_id == 1:
            meta = json.loads(bytes(vlr.record_data).decode())
    return pts, crs, meta


def save_map(output_dir: Path, points: np.ndarray, crs: MapCRS,
             intensity: np.ndarray | None = None, stem: str = "map") -> dict[str, str]:
    """Write ``map.las``, ``map.ply``, ``map.pcd`` into ``output_dir``; returns the names."""
    from concurrent.futures import ThreadPoolExecutor

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    # the three files at once: laspy's and open3d's writers spend most of their time
    # without the GIL (1.2 M points: 0.52-0.62 s one after the other, 0.33-0.42 s so)
    with ThreadPoolExecutor(3, thread_name_prefix="map-file") as pool:
        writes = [pool.submit(save_las, output_dir / f"{stem}.las", points, crs, intensity),
                  pool.submit(save_ply, output_dir / f"{stem}.ply", points, intensity),
                  pool.submit(save_pcd, output_dir / f"{stem}.pcd", points, intensity)]
        for w in writes:
            w.result()  # (a writer's exception, raised here)
    names = {"map_las": f"{stem}.las", "map_ply": f"{stem}.ply", "map_pcd": f"{stem}.pcd"}
    missing = [n for n in names.values() if not (output_dir / n).exists()]
    if missing:  # open3d writes nothing for an empty cloud: never list a file not written
        _log.warning("map has %d points: %s not written", len(points), ", ".join(missing))
    else:
        _log.info("map written to %s (%d points)", output_dir, len(points))
    return {k: n for k, n in names.items() if n not in missing}
