"""Direct georeferencing: every LiDAR point mapped with the pose at its own time.

    p_map = t_nav(t_i) + R_nav(t_i) (R_bore p_L + a_lever),    t_i = t_stamp_i + clock_offset

``R_nav, t_nav`` come from :class:`lidar_registration.se3.PoseTrajectory` (the shared
interpolation: Slerp on SO(3), linear translation). For speed, :func:`georeference_points`
evaluates the trajectory at *time nodes* spaced ``slice_s`` apart across the scan
(one Slerp call of ~span/slice_s queries), and blends the two neighbouring node poses
linearly per point. Error bound of that blend against the exact per-point Slerp: for a
rotation rate ``w`` and node spacing ``d``, the blended rotation deviates from the geodesic
by at most ``(w d)^2 / 8`` rad (chord vs arc), and the translation (linear within a
trajectory interval) by at most ``a_max d^2 / 4`` when a trajectory epoch falls between
two nodes. Default ``d = 0.2 ms``: with ``w = 2 rad/s`` and a 120 m return, <= 2.4e-6 m;
with ``a = 10 m/s^2``, <= 1e-7 m. The blend is evaluated in chunks of points, in float32
(node tables: the rotation with the boresight folded in, and the translation relative to
the scan's first node, a few metres, so <= 1e-6 m): rounding of the rotation entries and
of the float32 sums of ~r-sized terms gives <= ~1.5e-7 r, i.e. <= 2e-5 m at 140 m
(measured 1.9e-5 m on the benchmark's +-80 m cube); the scan's origin is added in float64.
``slice_s = 0`` uses the exact per-point Slerp in float64.

Configuration: :class:`GeoreferenceConfig` (ROS parameters of the ``georeference`` node)
with the nested :class:`CalibrationConfig` (the calibration YAML of DEVELOPING.md) and
:class:`lidar_registration.gnss_ins.FusionConfig`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from lidar_registration.gnss_ins import FusionConfig
from lidar_registration.se3 import PoseTrajectory

__all__ = [
    "CalibrationConfig",
    "GeoreferenceConfig",
    "georeference_points",
    "georeferenced_array",
    "georeferenced_dtype",
    "load_calibration_yaml",
]

log = logging.getLogger(__name__)

#: node-spacing cap: a cloud whose time span would need more nodes uses a wider spacing
MAX_NODES = 200_000
#: points per chunk of the node blend: its temporaries (<= 0.8 MB) stay cache-resident and
#: come from the heap (measured: 0 page faults per 130k-point call, 1700 with 16384)
_CHUNK = 8192


@dataclass(frozen=True)
class CalibrationConfig:
    """Mounting and clock calibration: the DEVELOPING.md calibration YAML (``calibration.*``).

    ``lever_arm_m``: LiDAR origin in base_link; ``boresight_rpy_deg``: ``R_base_lidar =
    Rotation.from_euler("xyz", rpy, degrees=True)``; ``gnss_lever_arm_m``: antenna phase
    centre in base_link; ``lidar_clock_offset_s``: ``t_true = t_lidar_stamp + offset``;
    ``odom_scale``: true speed = ``odom_scale`` x reported speed.
    """

    lever_arm_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    boresight_rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    gnss_lever_arm_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    lidar_clock_offset_s: float = 0.0
    odom_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("lever_arm_m", "boresight_rpy_deg", "gnss_lever_arm_m"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"calibration.{name} needs 3 finite values")
        if not math.isfinite(self.lidar_clock_offset_s) or abs(self.lidar_clock_offset_s) > 1.0:
            raise ValueError("calibration.lidar_clock_offset_s must be finite and |.| <= 1 s")
        if not self.odom_scale > 0:
            raise ValueError("calibration.odom_scale must be > 0")

    @property
    def R_base_lidar(self) -> np.ndarray:
        """Boresight rotation matrix."""
        return Rotation.from_euler("xyz", self.boresight_rpy_deg, degrees=True).as_matrix()

    @property
    def T_base_lidar(self) -> np.ndarray:
        """``[[R_bore, a_lever], [0, 1]]``."""
        T = np.eye(4)
        T[:3, :3] = self.R_base_lidar
        T[:3, 3] = np.asarray(self.lever_arm_m, float)
        return T

    def as_dict(self) -> dict:
        """Plain mapping in the calibration YAML format."""
        return {"lever_arm_m": [float(x) for x in self.lever_arm_m],
                "boresight_rpy_deg": [float(x) for x in self.boresight_rpy_deg],
                "gnss_lever_arm_m": [float(x) for x in self.gnss_lever_arm_m],
                "lidar_clock_offset_s": float(self.lidar_clock_offset_s),
                "odom_scale": float(self.odom_scale)}

    @classmethod
    def from_dict(cls, d: dict) -> CalibrationConfig:
        """From the YAML mapping; unknown keys (e.g. sigmas) are ignored."""
        kw = {}
        for k in ("lever_arm_m", "boresight_rpy_deg", "gnss_lever_arm_m"):
            if k in d:
                kw[k] = [float(x) for x in d[k]]
        for k in ("lidar_clock_offset_s", "odom_scale"):
            if k in d:
                kw[k] = float(d[k])
        return cls(**kw)

    @classmethod
    def from_T_base_lidar(cls, T_base_lidar: np.ndarray, base: CalibrationConfig | None = None
                          ) -> CalibrationConfig:
        """Lever arm and boresight from a 4x4 mounting (e.g. read from ``/tf_static``)."""
        base = base or cls()
        rpy = Rotation.from_matrix(np.asarray(T_base_lidar)[:3, :3]).as_euler("xyz",
                                                                               degrees=True)
        return cls([float(x) for x in np.asarray(T_base_lidar)[:3, 3]],
                   [float(x) for x in rpy], list(base.gnss_lever_arm_m),
                   base.lidar_clock_offset_s, base.odom_scale)


def load_calibration_yaml(path: str | Path) -> CalibrationConfig:
    """Read a calibration YAML (top level, or under a ``calibration:`` key)."""
    doc = yaml.safe_load(Path(path).read_text()) or {}
    if "calibration" in doc and isinstance(doc["calibration"], dict):
        doc = doc["calibration"]
    return CalibrationConfig.from_dict(doc)


@dataclass(frozen=True)
class GeoreferenceConfig:
    """Parameters of the ``georeference`` node (and of the offline georeferencing)."""

    map_frame: str = "map"
    base_frame: str = "base_link"
    lidar_frame: str = "lidar"
    map_projection: str = "enu"            # enu | utm (points and trajectory in that grid)
    datum_lat_deg: float = float("nan")    # NaN: the first good fix
    datum_lon_deg: float = float("nan")
    datum_h_m: float = float("nan")
    utm_epsg: int = 0                      # 0: zone of the datum
    calibration_file: str = ""             # optional calibration YAML (overrides calibration.*)
    use_tf_static: bool = True             # mounting from /tf_static when present
    slice_s: float = 0.0002                # time-node spacing of the interpolation (0 exact)
    max_waiting_clouds: int = 10
    max_wait_s: float = 2.0                # bag time a cloud may wait for the trajectory
    odometry_rate_hz: float = 50.0         # 0: every IMU sample
    #: the published position covariance is never below the last fix's covariance (the
    #: filter's own covariance assumes white GNSS noise; real errors are correlated)
    fix_covariance_floor: bool = True
    publish_tf: bool = True
    offline_smoothing: bool = False        # finalize(): RTS-smoothed trajectory products
    #: offline mode: clouds wait for finalize() in memory up to this many MB (as decoded
    #: point arrays), beyond it on disk (.npy in a temporary folder)
    spool_memory_mb: float = 1024.0
    #: offline mode: finalize() georeferences the spooled clouds ahead in a forked worker
    #: process (numpy only, results through shared memory) while this process publishes
    #: them; the outputs are the same bytes. False, or a failed worker: all in this process
    finalize_worker: bool = True
    output_dir: str = ""
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)

    def __post_init__(self) -> None:
        if self.map_projection not in ("enu", "utm"):
            raise ValueError("map_projection must be 'enu' or 'utm'")
        if not self.slice_s >= 0 or self.slice_s > 0.01:
            raise ValueError("slice_s must be within [0, 0.01] s")
        if self.max_waiting_clouds < 0 or not self.max_wait_s >= 0:
            raise ValueError("max_waiting_clouds / max_wait_s must be >= 0")
        if not self.odometry_rate_hz >= 0:
            raise ValueError("odometry_rate_hz must be >= 0")
        if not self.spool_memory_mb >= 0:
            raise ValueError("spool_memory_mb must be >= 0")
        given = [math.isfinite(v) for v in (self.datum_lat_deg, self.datum_lon_deg)]
        if any(given) and not all(given):
            raise ValueError("datum_lat_deg and datum_lon_deg go together")

    @property
    def datum_given(self) -> bool:
        return math.isfinite(self.datum_lat_deg) and math.isfinite(self.datum_lon_deg)

    def effective_calibration(self) -> CalibrationConfig:
        """``calibration_file`` when set, else the ``calibration`` section."""
        if self.calibration_file:
            return load_calibration_yaml(self.calibration_file)
        return self.calibration


def georeference_points(trajectory: PoseTrajectory, points_lidar: np.ndarray,
                        stamps_ns: np.ndarray, T_base_lidar: np.ndarray,
                        clock_offset_s: float = 0.0, slice_s: float = 0.0002,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Map LiDAR points to the map frame with the pose at each point's own time.

    ``trajectory``: ``T_map_base(t)``; ``points_lidar`` (N, 3); ``stamps_ns`` (N,) int64
    absolute LiDAR-clock times; ``T_base_lidar`` the mounting. Returns ``(points_map (N, 3)
    float64, valid (N,))``; invalid points (non-finite input, or a time outside the
    trajectory) are NaN. Vectorised; see the module docstring for the node-blend bound.
    """
    pts = np.asarray(points_lidar).reshape(-1, 3)
    t_true = np.asarray(stamps_ns, dtype=np.int64).reshape(-1) + int(round(clock_offset_s * 1e9))
    n = len(pts)
    if n == 0:
        return np.full((0, 3), np.nan), np.zeros(0, bool)
    valid = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2]) & trajectory.covers(t_true)
    if not valid.any():
        return np.full((n, 3), np.nan), valid
    T = np.asarray(T_base_lidar, float)
    R_bore, lever = T[:3, :3], T[:3, 3]
    if slice_s <= 0:
        q = pts[valid]
        q = np.column_stack([q @ R_bore[0], q @ R_bore[1], q @ R_bore[2]]) + lever
        rot, trans, _ = trajectory.interpolate(t_true[valid])
        out = np.full((n, 3), np.nan)
        out[valid] = rot.apply(q) + trans
        return out, valid
    all_valid = bool(valid.all())
    tv = t_true if all_valid else t_true[valid]
    t_lo = int(tv.min())
    t_hi = int(tv.max())
    span = t_hi - t_lo
    step = max(int(round(slice_s * 1e9)), 1)
    k_nodes = min(max(2, -(-span // step) + 1), MAX_NODES)
    # nodes exactly spanning [t_lo, t_hi] (spacing <= slice_s unless capped by MAX_NODES)
    node_t = t_lo + np.round(np.arange(k_nodes) * (span / (k_nodes - 1))).astype(np.int64)
    rot, trans, _ = trajectory.interpolate(node_t)
    # per node: R' = R_nav R_bore, t' = t_nav + R_nav a_lever (relative to the first node's
    # t', so that it fits float32); per point a linear blend of the two neighbouring nodes
    R_nav = rot.as_matrix()
    Rp = (R_nav @ R_bore).reshape(k_nodes, 9)
    tp = trans + R_nav @ lever
    origin = tp[0].copy()
    # one contiguous float32 row per table entry
    tab = np.zeros((24, k_nodes), np.float32)
    tab[0:9] = Rp.T
    tab[9:12] = (tp - origin).T
    tab[12:21, :-1] = (Rp[1:] - Rp[:-1]).T
    tab[21:24, :-1] = (tp[1:] - tp[:-1]).T
    scale = (k_nodes - 1) / span if span > 0 else 0.0
    pv = np.asarray(points_lidar).reshape(-1, 3)
    if not all_valid:
        pv = pv[valid]
    res = np.empty((len(tv), 3))
    # in chunks: the per-point temporaries stay in cache and their memory is reused (fresh
    # 10 MB temporaries cost more in page faults than the arithmetic)
    for c0 in range(0, len(tv), _CHUNK):
        c1 = min(c0 + _CHUNK, len(tv))
        u = (tv[c0:c1] - t_lo).astype(np.float64) * scale
        k = np.minimum(u.astype(np.intp), k_nodes - 2)
        w = (u - k).astype(np.float32)
        if bool(np.all(k[1:] >= k[:-1])):
            # time-ordered points (a sweep): a run-length repeat of the node columns, a
            # sequential copy (several times faster than a gather)
            k_a = int(k[0])
            cnt = np.bincount(k - k_a, minlength=int(k[-1]) - k_a + 1)
            G = np.repeat(tab[:, k_a:k_a + len(cnt)], cnt, axis=1)
        else:
            G = np.take(tab, k, axis=1)
        x, y, z = (np.ascontiguousarray(pv[c0:c1, i], dtype=np.float32) for i in range(3))
        for i in range(3):
            r = 3 * i
            a = G[r] * x                        # row i of R'_k p_L + t'_k
            a += G[r + 1] * y
            a += G[r + 2] * z
            a += G[9 + i]
            d = G[12 + r] * x                   # row i of (R'_k+1 - R'_k) p_L + dt'
            d += G[13 + r] * y
            d += G[14 + r] * z
            d += G[21 + i]
            d *= w
            a += d
            np.add(a, origin[i], out=res[c0:c1, i])
    if all_valid:
        return res, valid
    out = np.full((n, 3), np.nan)
    out[valid] = res
    return out, valid


def georeferenced_dtype(dtype_in: np.dtype) -> np.dtype:
    """The record dtype of :func:`georeferenced_array` for input points of ``dtype_in``:
    x/y/z ``<f8``, the other input fields (little-endian, packed), ``t_abs`` ``<f8``."""
    descr = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    for n in dtype_in.names:
        if n in ("x", "y", "z", "t_abs"):
            continue
        base, shape = dtype_in.fields[n][0].base, dtype_in.fields[n][0].shape
        descr.append((n, base.newbyteorder("<"), shape) if shape else
                     (n, base.newbyteorder("<")))
    descr.append(("t_abs", "<f8"))
    return np.dtype(descr)


def georeferenced_array(array_in: np.ndarray, points_map: np.ndarray,
                        stamps_ns: np.ndarray) -> np.ndarray:
    """The output record array: the input's fields kept, x/y/z float64 map coordinates,
    plus ``t_abs`` float64 seconds (absolute LiDAR-clock time of each point).

    Same point order and count as the input (invalid points are NaN, not dropped).
    """
    names = [n for n in array_in.dtype.names if n not in ("x", "y", "z", "t_abs")]
    out = np.empty(array_in.shape[0], dtype=georeferenced_dtype(array_in.dtype))
    out["x"] = points_map[:, 0]
    out["y"] = points_map[:, 1]
    out["z"] = points_map[:, 2]
    for n in names:
        out[n] = array_in[n]
    st = np.asarray(stamps_ns, np.int64)
    sec = st // 1_000_000_000
    out["t_abs"] = sec.astype(np.float64) + (st - sec * 1_000_000_000).astype(np.float64) * 1e-9
    return out
