"""WGS84 <-> local ENU for the simulator (its own code path, pyproj ECEF based).

The simulator deliberately does not use ``lidar_registration.geodesy`` (which the
algorithms under test use): the truth must come from an independent path.
"""

from __future__ import annotations

import numpy as np
from pyproj import Transformer

_GEODETIC_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
_ECEF_TO_GEODETIC = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)


def _transform(transformer, a, b, c):
    """Vectorised transform (pyproj 3.7 takes size-1 arrays down a deprecated scalar path,
    so those are padded)."""
    a, b, c = (np.ascontiguousarray(np.atleast_1d(v), dtype=np.float64).reshape(-1)
               for v in (a, b, c))
    n = len(a)
    if n == 1:
        a, b, c = (np.repeat(v, 2) for v in (a, b, c))
    x, y, z = transformer.transform(a, b, c)
    return np.asarray(x)[:n], np.asarray(y)[:n], np.asarray(z)[:n]


class LocalEnu:
    """A local East-North-Up tangent frame at a WGS84 origin (ellipsoidal height)."""

    def __init__(self, lat_deg: float, lon_deg: float, h_m: float):
        self.lat_deg = float(lat_deg)
        self.lon_deg = float(lon_deg)
        self.h_m = float(h_m)
        x0, y0, z0 = _transform(_GEODETIC_TO_ECEF, self.lon_deg, self.lat_deg, self.h_m)
        self.ecef0 = np.array([x0[0], y0[0], z0[0]])
        lat, lon = np.radians(self.lat_deg), np.radians(self.lon_deg)
        sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
        # Rows: east, north, up unit vectors in ECEF.
        self.R_enu_ecef = np.array([
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ])

    def to_geodetic(self, points_enu: np.ndarray) -> np.ndarray:
        """ENU (N, 3) metres -> (N, 3) [lat_deg, lon_deg, h_m]."""
        points_enu = np.atleast_2d(np.asarray(points_enu, dtype=np.float64))
        ecef = points_enu @ self.R_enu_ecef + self.ecef0
        lon, lat, h = _transform(_ECEF_TO_GEODETIC, ecef[:, 0], ecef[:, 1], ecef[:, 2])
        return np.column_stack([lat, lon, h])

    def from_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """WGS84 arrays -> (N, 3) ENU metres."""
        x, y, z = _transform(_GEODETIC_TO_ECEF, lon_deg, lat_deg, h_m)
        ecef = np.column_stack([x, y, z])
        return (ecef - self.ecef0) @ self.R_enu_ecef.T

    def as_dict(self) -> dict:
        """The origin as written to scenario.json."""
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "h_m": self.h_m}
