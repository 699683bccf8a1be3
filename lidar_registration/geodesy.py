"""WGS84 <-> local ENU (tangent plane at a datum) and UTM, via pyproj.

The map frame of the package is either a local East-North-Up tangent plane at a
WGS84 datum (``LocalFrame(kind="enu")``) or a UTM zone (``kind="utm"``, EPSG
326xx / 327xx). Every output records :meth:`LocalFrame.describe` so a surveyor
can reproject the products.

ENU is computed exactly (geodetic -> ECEF -> rotation at the datum), not with a
flat-earth approximation; heights are WGS84 ellipsoidal heights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pyproj import CRS, Transformer

__all__ = [
    "Datum",
    "LocalFrame",
    "ecef_to_geodetic",
    "geodetic_to_ecef",
    "utm_epsg_for",
]

_ECEF = "EPSG:4978"
_LLH = "EPSG:4979"  # WGS84 3D: lon, lat, ellipsoidal height (always_xy)

_TO_ECEF = Transformer.from_crs(_LLH, _ECEF, always_xy=True)
_FROM_ECEF = Transformer.from_crs(_ECEF, _LLH, always_xy=True)


def _transform3(tr: Transformer, a, b, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pyproj transform of broadcast arrays, keeping the input shape (0-d included)."""
    a, b, c = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float),
                                  np.asarray(c, float))
    shape = a.shape
    if a.size == 1:  # pyproj's scalar path wants Python floats
        x, y, z = tr.transform(float(a.ravel()[0]), float(b.ravel()[0]), float(c.ravel()[0]))
        return (np.full(shape, x), np.full(shape, y), np.full(shape, z))
    x, y, z = tr.transform(a.ravel(), b.ravel(), c.ravel())
    return (np.asarray(x).reshape(shape), np.asarray(y).reshape(shape),
            np.asarray(z).reshape(shape))


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> np.ndarray:
    """WGS84 geodetic (degrees, ellipsoidal metres) -> ECEF (..., 3) metres."""
    x, y, z = _transform3(_TO_ECEF, lon_deg, lat_deg, h_m)
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (..., 3) -> (lat_deg, lon_deg, h_m)."""
    xyz = np.asarray(xyz, float)
    lon, lat, h = _transform3(_FROM_ECEF, xyz[..., 0], xyz[..., 1], xyz[..., 2])
    return lat, lon, h


def utm_epsg_for(lat_deg: float, lon_deg: float) -> int:
    """EPSG code of the WGS84 UTM zone containing (lat, lon): 326zz north, 327zz south."""
    zone = math.floor((lon_deg + 180.0) / 6.0) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


@dataclass(frozen=True)
class Datum:
    """A WGS84 point (degrees, ellipsoidal height in metres)."""

    lat_deg: float
    lon_deg: float
    h_m: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lat_deg) and np.isfinite(self.lon_deg)
                and np.isfinite(self.h_m)):
            raise ValueError("datum must be finite")
        if not -90.0 <= self.lat_deg <= 90.0 or not -180.0 <= self.lon_deg <= 360.0:
            raise ValueError(f"datum out of range: {self.lat_deg}, {self.lon_deg}")


@dataclass(frozen=True)
class LocalFrame:
    """The map frame: ``kind="enu"`` (tangent plane at ``datum``) or ``"utm"``.

    For UTM the datum only picks the zone (unless ``epsg`` is given) and is kept as
    a reference; map coordinates are then (easting, northing, ellipsoidal height).
    """

    datum: Datum
    kind: str = "enu"
    epsg: int = 0
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in ("enu", "utm"):
            raise ValueError(f"unknown map frame kind {self.kind!r} (enu | utm)")
        if self.kind == "utm" and not self.epsg:
            object.__setattr__(self, "epsg", utm_epsg_for(self.datum.lat_deg,
                                                          self.datum.lon_deg))
        lat = math.radians(self.datum.lat_deg)
        lon = math.radians(self.datum.lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        so, co = math.sin(lon), math.cos(lon)
        # rows: east, north, up expressed in ECEF (R_enu_ecef)
        self._cache["R_enu_ecef"] = np.array([
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ])
        self._cache["origin_ecef"] = geodetic_to_ecef(self.datum.lat_deg, self.datum.lon_deg,
                                                      self.datum.h_m)
        if self.kind == "utm":
            self._cache["to_utm"] = Transformer.from_crs(_LLH, CRS.from_epsg(self.epsg),
                                                         always_xy=True)
            self._cache["from_utm"] = Transformer.from_crs(CRS.from_epsg(self.epsg), _LLH,
                                                           always_xy=True)

    # --- conversions -------------------------------------------------------------
    def to_map(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """WGS84 -> map coordinates (..., 3)."""
        if self.kind == "utm":
            e, n, h = _transform3(self._cache["to_utm"], lon_deg, lat_deg, h_m)
            return np.stack([e, n, h], axis=-1)
        ecef = geodetic_to_ecef(lat_deg, lon_deg, h_m)
        return (ecef - self._cache["origin_ecef"]) @ self._cache["R_enu_ecef"].T

    def from_map(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map coordinates (..., 3) -> (lat_deg, lon_deg, h_m)."""
        xyz = np.asarray(xyz, float)
        if self.kind == "utm":
            lon, lat, h = _transform3(self._cache["from_utm"], xyz[..., 0], xyz[..., 1],
                                      xyz[..., 2])
            return lat, lon, h
        ecef = xyz @ self._cache["R_enu_ecef"] + self._cache["origin_ecef"]
        return ecef_to_geodetic(ecef)

    def convert_to(self, other: LocalFrame, xyz: np.ndarray) -> np.ndarray:
        """Re-express map coordinates of this frame in ``other`` (exact, via WGS84)."""
        if other == self:
            return np.asarray(xyz, float)
        return other.to_map(*self.from_map(xyz))

    @property
    def R_enu_ecef(self) -> np.ndarray:
        return self._cache["R_enu_ecef"].copy()

    def describe(self) -> dict:
        """The frame's definition as a dict (written into every product header)."""
        d = {"kind": self.kind, "datum_lat_deg": self.datum.lat_deg,
             "datum_lon_deg": self.datum.lon_deg, "datum_h_m": self.datum.h_m,
             "ellipsoid": "WGS84", "height": "ellipsoidal"}
        if self.kind == "utm":
            d["epsg"] = int(self.epsg)
        return d

    def header_line(self) -> str:
        """One-line ``key=value`` text form of :meth:`describe` for file headers."""
        return " ".join(f"{k}={v}" for k, v in self.describe().items())

    @classmethod
    def from_description(cls, d: dict) -> LocalFrame:
        """Inverse of :meth:`describe` (values may be strings, as parsed from a header)."""
        datum = Datum(float(d["datum_lat_deg"]), float(d["datum_lon_deg"]),
                      float(d.get("datum_h_m", 0.0)))
        return cls(datum, str(d.get("kind", "enu")), int(d.get("epsg", 0) or 0))

    @classmethod
    def parse_header_line(cls, line: str) -> LocalFrame:
        """Inverse of :meth:`header_line` (tolerates a leading ``#`` and a prefix)."""
        fields = {}
        for tok in line.lstrip("#").split():
            if "=" in tok:
                k, v = tok.split("=", 1)
                fields[k] = v
        return cls.from_description(fields)
