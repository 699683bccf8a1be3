"""Ground (road point) removal for sparse and spinning LiDARs.

Two methods, selected by :attr:`GroundConfig.method`:

``line_sweep`` (METHODS.md section 2, Mureşan et al.)
    The polar / line-sweep histogram. In the side view (horizontal distance ``r``
    against height ``z``) lines through an origin at ground level are swept over a
    range of pitch angles; a histogram counts the points lying within a band of
    each line and the line with most points is the road. Points higher than
    ``prefilter_height_m`` above the expected road are left out of the histogram
    (optionally high-reflectance points, e.g. lane markings, are always kept).

    Robustness to slopes and curbs: the road line is fitted **per azimuth sector
    and per distance band, chained**. Every azimuth sector (``sector_deg`` wide)
    gets a piecewise-linear road profile over the distance bands ``band_edges_m``.
    The lines of band ``k`` are swept through the sector's anchor: where the last
    band with a trusted fit had its data (initially ``(0, -h)``, ``h`` the height of
    the cloud frame's origin above the road, a parameter estimated robustly from the
    scan). The winner (middle of the histogram plateau) is refined by least squares
    over its inliers (offset and slope when they spread over >= 1 m of range, so a
    curb or a grade change re-anchors the profile). Safeguards: the pitch may change
    by ``max_pitch_change_deg`` from band to band, by ``ring_max_change_deg`` when the
    line rests on one ring (a ring on an object face looks like road); a sector whose
    pitch deviates from its neighbours' median is replaced by it; an unsupported
    sector continues its own line (borrows its neighbours' before it has any road;
    with ``level_start`` the first band starts from the level road under the vehicle);
    ground candidates at the foot of a vertical surface (``column_height_m``; also when the
    foot lies below the road line, ``column_relative``) are not ground; with a ring field,
    candidates a ring shows above the road beyond 20 m (``occluder_height_m``) or on a
    curb face nearer (``face_min_m``) are not. A slope
    ahead, a roll of the vehicle (left and right sectors see different slopes) and a curb
    (a 0.15 m step, inside the tolerance) are followed.

``zvar`` (METHODS.md section 3, Li et al.)
    Occupancy grid; a cell whose z standard deviation is below a threshold and
    whose mean height is near the local lowest cell is ground.

Both return a :class:`GroundResult`: the per-point ground mask and the height of
every point above the local road surface (used by the elevation grid).

Frame: points are in a vehicle-fixed frame with z up (the LiDAR frame or
``base_link``), x forward. Invalid (non-finite) points are never ground and get
a NaN height.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from lidar_registration.arrays import finite_rows

__all__ = [
    "GroundConfig",
    "GroundResult",
    "classify_ground",
    "estimate_sensor_height",
    "line_sweep_ground",
    "zvar_ground",
]

_LOG = logging.getLogger(__name__)

METHODS = ("line_sweep", "zvar")
# the elevation spread (tan, std) within one scan line above which it is taken for no ring
_RING_MAX_SPREAD_TAN = math.tan(math.radians(1.0))


@dataclass(frozen=True)
class GroundConfig:
    """Parameters of the ground classifier (ROS parameters ``ground.*``)."""

    method: str = "line_sweep"
    """``line_sweep`` (polar line-sweep histogram) or ``zvar`` (z-variance grid)."""
    sensor_height_m: float = 1.8
    """Prior height of the cloud frame's origin above the road (TF z when known)."""
    estimate_sensor_height: bool = True
    """Estimate the height from the scan (mode of near-range low points)."""
    height_search_m: float = 0.6
    """Search window around the prior for the height estimate."""
    prefilter_height_m: float = 0.5
    """Points higher than this above the expected road stay out of the histogram."""
    prefilter_slope_deg: float = 0.0
    """The pre-filter height grows by tan(this) per metre from the anchor (the road line
    is extrapolated from the last supported band, so far bands allow more)."""
    band_m: float = 0.2
    """Full width of the band around a swept line in which points are counted."""
    ground_tolerance_m: float = 0.2
    """A point up to this height above the fitted road (or below it) is ground."""
    pitch_min_deg: float = -10.0
    pitch_max_deg: float = 10.0
    pitch_step_deg: float = 0.2
    sector_deg: float = 10.0
    """Azimuth sector width for the per-sector road profile."""
    band_edges_m: list[float] = field(
        default_factory=lambda: [0.0, 6.0, 12.0, 20.0, 30.0, 42.0, 60.0, 85.0, 120.0]
    )
    """Distance bands (horizontal range) of the chained road profile."""
    min_support: int = 4
    """Minimum histogram count for a sector/band line to be trusted."""
    max_pitch_change_deg: float = 5.0
    """Largest pitch change of the road line from one distance band to the next."""
    fit_max_points: int = 12000
    """The profile is fitted on a random subsample of about this many points (thinning
    only points nearer than ``fit_dense_range_m``)."""
    fit_dense_range_m: float = 20.0
    ring_spread_m: float = 1.0
    ring_max_change_deg: float = 1.0
    """A line whose inliers lie within ``ring_spread_m`` of one distance (one ring) may
    change the road pitch by at most this (a ring on an object face looks like road)."""
    level_start: bool = True
    """The first band's road line is held within ``max_pitch_change_deg`` of the road under
    the vehicle (level in its frame, or the own-lane pitch when the height estimate finds
    it), as later bands are held to the previous band's pitch; False: any pitch in the
    swept range (a car face next to a bumper scanner then becomes the road)."""
    level_ring_rise_m: float = 0.3
    """With ``level_start``: a one-ring line before any road is no road when it lies more
    than this above (or below) the level road at its ring."""
    compact_max_coverage: float = 0.0
    """> 0: a trusted line in a band beyond ``compact_min_range_m`` whose inliers cover
    less than this fraction of the sector's azimuth span (a car's ring, not a road ring)
    is no road: the road continues, the arc's points are not ground; 0: off."""
    compact_min_range_m: float = 30.0
    lowest_line_fraction: float = 0.25
    """> 0: in bands from ``lowest_line_min_range_m`` on, the road is the *lowest* swept line
    with at least this fraction of the best line's count (and ``min_support``), not the
    line with most points: beyond the last road ring an object's lowest ring (a car's
    bumper, a parked car's side) outnumbers the far road ring behind it, yet lies above
    it (the ground is the lowest surface); 0: the line with most points (the method)."""
    lowest_line_min_range_m: float = 30.0
    neighbour_sectors: int = 2
    sector_outlier_deg: float = 1.0
    """A sector's road pitch deviating more than this from its neighbours' median is
    replaced (an object's lowest ring taken for road)."""
    """A sector with too little support takes the line of its ±N neighbouring sectors."""
    column_height_m: float = 0.05
    """A ground candidate with a point more than this above it in its ``step_cell_m``
    cell is on a vertical surface (wall, pole or car foot): not ground; 0 disables."""
    column_top_m: float = 2.0
    """Only points up to this height above the road make a column (not a tunnel ceiling
    or a tree canopy over the road)."""
    column_relative: bool = True
    """A candidate below the road line whose cell holds a point above the band counts the
    points more than ``ground_tolerance_m + column_height_m`` above itself too (at least
    two make the column): where the road line runs above a wall's foot (a bumper scanner's
    sector without road returns, continued level), the wall's lowest rings lie in or below
    the road band and only its top ring rises past it; False: from the road line only."""
    step_height_m: float = 0.0
    """Ground candidates more than this above the lowest point around their cell are not
    ground (curb faces; also sidewalk edges, so off by default); 0 disables."""
    step_cell_m: float = 0.25
    step_extent_m: float = 60.0
    occluder_height_m: float = 0.35
    """> 0 (needs a ring/layer field): a ground candidate beyond ``occluder_min_range_m``
    that its own ring (scan line) shows to be more than this above the road is no road.
    A downward ring meets the road at the range ``R`` where it reaches it; a return of
    the same ring at a nearer range ``r`` (elevation ``e``) is ``(R - r) tan|e|`` above
    that road. ``R`` is the farthest return of the ring within ``occluder_window_deg``
    of azimuth. A grazing ring on the lowest decimetres of a parked car at 45 m lies within
    the road tolerance of the road line, but the same ring reaches the road metres
    farther beside the car; a sidewalk (0.15 m) stays below the threshold; 0: off."""
    occluder_min_range_m: float = 20.0
    occluder_max_range_m: float = 200.0
    """Only candidates from ``occluder_min_range_m`` up to this range are tested."""
    occluder_window_deg: float = 10.0
    """Azimuth half-window (deg) in which the ring's farthest return is sought."""
    occluder_gap_far: bool = True
    """Azimuths (1-degree bins) where a ring has no return at all, between azimuths where it
    has returns, count as beyond the sensor's range (a downward ring without a return did
    not meet the road within range); False: they are ignored (a sensor with dropouts on
    dark surfaces)."""
    occluder_gap_window_deg: float = 5.0
    """Half-window (deg) of such a gap's influence."""
    occluder_gap_range_m: float = 100.0
    """The range taken for such a gap (about the sensor's maximum range)."""
    face_min_m: float = 0.03
    """> 0 (needs a ring/layer field): a ground candidate nearer than ``face_max_range_m``
    that its own ring would reach the road (the ring's farthest return within
    ``occluder_window_deg``) between ``face_min_m`` and ``face_max_m`` below it is on a low
    vertical face (a curb face): not ground, and left out of the grid (NaN height). A
    ring meets a raised plane (a sidewalk) at exactly its height, the road at about 0; a
    curb face lies between; 0: off."""
    face_max_m: float = 0.12
    face_max_range_m: float = 20.0
    face_window_deg: float = 3.0
    """Azimuth half-window (deg) of the face test's farthest return (narrower than the
    occluder's: the road a near ring reaches varies with azimuth)."""
    use_reflectance: bool = False
    """Keep high-reflectance points (lane markings) in the histogram regardless of height."""
    reflectance_threshold: float = 0.8
    zvar_cell_m: float = 0.5
    zvar_max_std_m: float = 0.05
    zvar_max_step_m: float = 0.3
    """zvar: a flat cell higher than this above the local lowest cell is not ground."""
    zvar_neighbourhood_m: float = 4.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"ground.method must be one of {METHODS}, got {self.method!r}")
        if not self.pitch_min_deg < self.pitch_max_deg:
            raise ValueError("ground.pitch_min_deg must be < ground.pitch_max_deg")
        if self.pitch_min_deg < -45.0 or self.pitch_max_deg > 45.0:
            raise ValueError("ground pitch range must lie within [-45, 45] degrees")
        if self.pitch_step_deg <= 0.0:
            raise ValueError("ground.pitch_step_deg must be > 0")
        if not 0.0 < self.sector_deg <= 360.0:
            raise ValueError("ground.sector_deg must be in (0, 360]")
        edges = list(self.band_edges_m)
        if len(edges) < 2 or edges[0] != 0.0 or any(b <= a for a, b in zip(edges, edges[1:])):
            raise ValueError("ground.band_edges_m must start at 0 and increase strictly")
        for name in ("band_m", "ground_tolerance_m", "prefilter_height_m", "zvar_cell_m",
                     "zvar_max_std_m", "zvar_neighbourhood_m"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"ground.{name} must be > 0")
        if self.height_search_m < 0.0 or self.min_support < 1:
            raise ValueError("ground.height_search_m must be >= 0 and min_support >= 1")
        if self.face_min_m > 0.0 and not (self.face_max_m > self.face_min_m
                                          and self.face_window_deg >= 0.0):
            raise ValueError("ground.face_max_m must be > face_min_m and face_window_deg >= 0")


@dataclass
class GroundResult:
    """Output of :func:`classify_ground`.

    ``is_ground``: bool[N]; ``height_m``: float[N] height above the local road, in the
    points' precision (NaN for invalid and unclassified points and curb faces);
    ``valid``: bool[N] finite input points;
    ``sensor_height_m``: the origin height used; ``profile``: method-specific model
    (line_sweep: ``tan_pitch`` (S, B), ``z0`` (S, B), ``support`` (S, B)).
    """

    is_ground: np.ndarray
    height_m: np.ndarray
    valid: np.ndarray
    sensor_height_m: float
    method: str
    profile: dict = field(default_factory=dict)

    @property
    def n_ground(self) -> int:
        """Number of ground points."""
        return int(np.count_nonzero(self.is_ground))


def estimate_sensor_height(
    points: np.ndarray, prior_m: float, search_m: float, corridor_m: float = 1.5,
    x_max_m: float = 20.0, band_m: float = 0.1, max_pitch_deg: float = 10.0,
    min_points: int = 10, min_span_m: float = 4.0, max_points: int = 1500,
) -> float:
    """Height of the frame origin above the road, from the vehicle's own lane.

    The points of the corridor ``|y| < corridor_m``, ``1 m < |x| < x_max_m`` (the
    lane the vehicle drives on, ahead and behind) are fitted with a road line
    ``z = -h + x tan θ`` by a 2-D line-sweep histogram over ``h`` (2.5 cm steps within
    ``prior_m ± search_m``) and ``θ`` (``±max_pitch_deg``), so a pitched sensor (a
    forward-looking scanner tilted down, whose road appears as a tilted line) and an
    obstacle in the lane do not bias it. The winner is refined by least squares over
    its inliers. Returns the prior when fewer than ``min_points`` points support it or
    when they span less than ``min_span_m`` in distance (a single ring: height and
    pitch cannot be separated).
    """
    return _height_and_pitch(points, prior_m, search_m, corridor_m, x_max_m, band_m,
                             max_pitch_deg, min_points, min_span_m, max_points)[0]


def _height_and_pitch(
    points: np.ndarray, prior_m: float, search_m: float, corridor_m: float = 1.5,
    x_max_m: float = 20.0, band_m: float = 0.1, max_pitch_deg: float = 10.0,
    min_points: int = 10, min_span_m: float = 4.0, max_points: int = 1500,
) -> tuple[float, float | None]:
    """:func:`estimate_sensor_height` and the lane's pitch (``tan``; None: the prior)."""
    pts = _as_points(points)
    if search_m <= 0.0 or pts.shape[0] == 0:
        return float(prior_m), None
    with np.errstate(invalid="ignore"):   # NaN rows fail every comparison
        lane = np.flatnonzero(np.abs(pts[:, 1]) < corridor_m)   # cheap first cut
    # the few lane points in double precision (the full cloud stays as it is)
    ax = np.abs(pts[lane, 0]).astype(np.float64)
    zl = pts[lane, 2].astype(np.float64)
    sel = (ax > 1.0) & (ax < x_max_m) & (zl < -prior_m + search_m + 0.5)
    x, z = pts[lane[sel], 0].astype(np.float64), zl[sel]
    if x.size > max_points:  # subsample: the fit needs a few hundred points
        pick = _uniform(x.size) < max_points / x.size
        x, z = x[pick], z[pick]
    if x.size < min_points:
        return float(prior_m), None
    cands = prior_m + np.arange(-search_m, search_m + 1e-9, 0.05)
    step = math.radians(0.25)
    n_bins = int(2 * max_pitch_deg / 0.25) + 1
    theta_min = -math.radians(max_pitch_deg)
    # negative x: the same road line seen behind; mirror to positive distance
    sgn = np.sign(x)
    dr = np.abs(x)
    nc = cands.size
    # one histogram row per candidate height (all candidates in one pass)
    dz_all = ((z[None, :] + cands[:, None]) * sgn[None, :]).ravel()
    rows = np.repeat(np.arange(nc), x.size)
    ft = np.float32 if pts.dtype == np.float32 else np.float64   # the input's precision
    counts = _sweep_histogram(rows, np.tile(dr.astype(ft), nc), dz_all.astype(ft),
                              0.5 * band_m, theta_min, step, n_bins, nc)
    flat_best = int(np.argmax(counts))
    ib, jb = divmod(flat_best, n_bins)
    best = (int(counts[ib, jb]), float(cands[ib]), math.tan(theta_min + jb * step))
    n_best, h, tan_t = best
    if n_best < min_points:
        return float(prior_m), None
    inl = np.abs(z - (-h + x * tan_t)) <= 0.5 * band_m
    if np.ptp(dr[inl]) < min_span_m:  # one ring only: height and pitch are not separable
        return float(prior_m), None
    if np.count_nonzero(inl) >= 3:
        A = np.stack([np.ones(np.count_nonzero(inl)), x[inl]], axis=1)
        coef, *_ = np.linalg.lstsq(A, z[inl], rcond=None)
        if abs(-coef[0] - prior_m) <= search_m + 0.05:
            h = -float(coef[0])
            tan_t = float(coef[1])
    return float(h), float(tan_t)


def classify_ground(
    points: np.ndarray, config: GroundConfig, reflectance: np.ndarray | None = None,
    sensor_height_m: float | None = None, roi: np.ndarray | None = None,
    ring: np.ndarray | None = None, frame_index: np.ndarray | None = None,
) -> GroundResult:
    """Classify every point of ``points`` (N, 3) as ground or not (see module doc).

    ``sensor_height_m`` overrides ``config.sensor_height_m`` as the prior (e.g. from
    TF or a running estimate); with ``config.estimate_sensor_height`` the scan refines
    it (from the whole cloud). ``reflectance`` (N,) in [0, 1] is used when
    ``config.use_reflectance``. ``roi`` (N,) bool: classify only these points (e.g. the
    elevation grid's extent: the road profile is chained outward from the vehicle, so
    points beyond do not change it); the others are not ground, with a NaN height.
    ``ring`` (N,) int: the scan line (laser ring, layer) of every point, and for a fused
    cloud ``frame_index`` (N,) its source frame: used by the occluder test
    (``config.occluder_height_m``). Single or double precision input is used as it is
    (the classification itself runs in single precision).
    """
    pts = _column_major(_as_points(points))
    n = pts.shape[0]
    valid = finite_rows(pts)
    keep = valid if roi is None else (np.asarray(roi, dtype=bool).reshape(-1) & valid)
    sub = None if keep.all() else np.flatnonzero(keep)
    res = classify_subset(pts, valid, sub, config, reflectance=reflectance,
                          sensor_height_m=sensor_height_m, ring=ring,
                          frame_index=frame_index, sub_mask=None if sub is None else keep)
    if sub is not None:
        is_ground = np.zeros(n, dtype=bool)
        height = np.full(n, np.nan, dtype=res.height_m.dtype)
        is_ground[sub] = res.is_ground
        height[sub] = res.height_m
        res.is_ground, res.height_m = is_ground, height
        if roi is not None:
            res.profile["n_classified"] = int(sub.size)
    res.valid = valid
    return res


def classify_subset(
    pts: np.ndarray, valid: np.ndarray, sub: np.ndarray | None, config: GroundConfig,
    reflectance: np.ndarray | None = None, sensor_height_m: float | None = None,
    ring: np.ndarray | None = None, frame_index: np.ndarray | None = None,
    columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    sub_mask: np.ndarray | None = None,
) -> GroundResult:
    """:func:`classify_ground` of the points ``sub`` (indices of valid points of ``pts``;
    None: all points, all valid): the result's ``is_ground`` / ``height_m`` (in the points'
    precision) / ``valid`` are over ``sub`` only. The sensor height and the occluder test still use
    the whole cloud. ``columns``: ``(x, y, z)`` of the ``sub`` points as contiguous
    arrays (:func:`_columns`) when the caller has them (no second gather); ``sub_mask``
    the (N,) mask of ``sub``."""
    prior = config.sensor_height_m if sensor_height_m is None else float(sensor_height_m)
    if config.estimate_sensor_height:
        # (non-finite points fail every comparison of the corridor selection)
        h, lane_tan = _height_and_pitch(pts, prior, config.height_search_m)
    else:
        h, lane_tan = prior, None
    if columns is None:
        columns = _columns(pts, sub)
    x, y, z = columns
    m = x.size
    refl = reflectance
    if refl is not None and sub is not None:
        refl = np.asarray(refl).reshape(-1)[sub]
    polar = None
    if config.method == "zvar":
        res = zvar_ground(np.stack([x, y, z], axis=1), config, valid=np.ones(m, dtype=bool),
                          sensor_height_m=h)
        res.height_m = res.height_m.astype(x.dtype)
    else:
        bright = None
        if config.use_reflectance and refl is not None:
            bright = np.nan_to_num(np.asarray(refl, dtype=float).reshape(-1), nan=0.0) \
                > config.reflectance_threshold
        polar = _polar(x, y)
        res = _line_sweep(x, y, z, config, bright, h, lane_tan, polar)
    if config.step_height_m > 0.0:
        z_local = np.where(res.height_m < config.column_top_m, res.height_m, np.nan)
        local = local_structure_points(np.stack([x, y], axis=1), z_local, res.is_ground,
                                       config.step_cell_m, config.step_extent_m,
                                       config.step_height_m, config.column_height_m,
                                       cand_top=config.ground_tolerance_m)
        res.is_ground &= ~local
        res.profile["n_local_structure_points"] = int(np.count_nonzero(local))
    elif config.column_height_m > 0.0:
        # the foot of a wall, pole or car: ground candidates under raised points
        local = _column_points(x, y, res.height_m, res.is_ground, config)
        res.is_ground &= ~local
        res.profile["n_local_structure_points"] = int(np.count_nonzero(local))
    do_occ = config.occluder_height_m > 0.0 and ring is not None
    do_face = config.face_min_m > 0.0 and ring is not None
    if do_occ or do_face:
        x_min = None
        if sub is not None:
            x_min = float(x.min()) - 5.0 if m else None
        if polar is not None and x.dtype == np.float32:
            # the region's returns with the line sweep's range and azimuth (the same single
            # precision values); only ground candidates can be curb faces
            occ_in, face_in = _ring_tests_sub(
                pts, valid, ring, frame_index, config, x_min, do_occ, do_face,
                np.arange(pts.shape[0]) if sub is None else sub, sub_mask, x, z, *polar,
                res.is_ground)
        else:
            occ, face = _ring_tests(pts, valid, ring, frame_index, config, x_min, do_occ,
                                    do_face)
            occ_in, face_in = (occ, face) if sub is None else (occ[sub], face[sub])
    if do_face:
        # a curb face: no road, and no obstacle either (a NaN height keeps it out of the
        # grid); nearer than face_max_range_m, where the occluder test does not look
        face_in = face_in & res.is_ground
        res.is_ground &= ~face_in
        res.height_m[face_in] = np.nan
        res.profile["n_face_points"] = int(np.count_nonzero(face_in))
    if do_occ:
        hit = occ_in & res.is_ground
        res.is_ground &= ~occ_in
        # an occluder is above the road by at least the tolerance (the grid counts it)
        if hit.any():
            res.height_m[hit] = np.maximum(res.height_m[hit], config.ground_tolerance_m)
        res.profile["n_occluder_points"] = int(np.count_nonzero(hit))
    return res


def ring_occluders(pts: np.ndarray, valid: np.ndarray, ring: np.ndarray,
                   frame_index: np.ndarray | None, config: GroundConfig,
                   x_min_m: float | None = None) -> np.ndarray:
    """Points that their own ring shows to stand above the road (see
    :attr:`GroundConfig.occluder_height_m`).

    Per (source frame, ring) and 1-degree azimuth bin the farthest return below the
    sensor origin (z < 0) is kept (one ``np.maximum.at``), a maximum filter over
    ``±occluder_window_deg`` gives ``R``; a point at range ``r`` >= ``occluder_min_range_m``
    with ``(R - r) · (-z / r) > occluder_height_m`` is flagged. No loop over points.
    ``x_min_m``: only points with x at least this are tested and used (the region of
    interest's rear edge minus the window).
    """
    return _ring_tests(pts, valid, ring, frame_index, config, x_min_m, True, False)[0]


def ring_faces(pts: np.ndarray, valid: np.ndarray, ring: np.ndarray,
               frame_index: np.ndarray | None, config: GroundConfig,
               x_min_m: float | None = None) -> np.ndarray:
    """Points on a low vertical face (a curb face) by their own ring (see
    :attr:`GroundConfig.face_min_m`).

    As in :func:`ring_occluders`, ``R`` is the farthest return of the point's (source
    frame, ring) within ``±face_window_deg`` of azimuth (no-return azimuths between
    returns count as ``occluder_gap_range_m``), over all rings and ranges; a point nearer
    than ``face_max_range_m`` whose ring would reach that road ``(R - r) tan|e|`` between
    ``face_min_m`` and ``face_max_m`` below it is on a face: a ring meets a raised plane (a
    sidewalk, 0.15 m) at exactly its height, the road at about 0, a curb face between.
    """
    return _ring_tests(pts, valid, ring, frame_index, config, x_min_m, False, True)[1]


def _ring_tests(pts: np.ndarray, valid: np.ndarray, ring: np.ndarray,
                frame_index: np.ndarray | None, config: GroundConfig,
                x_min_m: float | None, occluders: bool, faces: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ring_occluders` and :func:`ring_faces` from one grouping of the returns
    (``occluders`` / ``faces``: which to compute; the other mask stays all False)."""
    n = pts.shape[0]
    occ = np.zeros(n, dtype=bool)
    face = np.zeros(n, dtype=bool)
    ring = np.asarray(ring).reshape(-1)
    if ring.size != n or n == 0:
        return occ, face
    idx = np.flatnonzero(_ring_selection(pts, valid, ring, x_min_m))
    if idx.size < 3:
        return occ, face
    # single precision is plenty for 1-degree bins and decimetre heights
    x, y, z = (c.astype(np.float32, copy=False) for c in _columns(pts, idx))
    part = _RingPart(np.sqrt(x * x + y * y), None, z, ring[idx],
                     None if frame_index is None or np.asarray(frame_index).size != n
                     else np.asarray(frame_index).reshape(-1)[idx], x, y)
    flags = _ring_core([part], config, occluders, faces)[0]
    if flags is not None:
        occ[idx[flags[0]]] = True
        face[idx[flags[1]]] = True
    return occ, face


def _ring_tests_sub(pts: np.ndarray, valid: np.ndarray, ring: np.ndarray,
                    frame_index: np.ndarray | None, config: GroundConfig,
                    x_min_m: float | None, occluders: bool, faces: bool,
                    sub: np.ndarray, in_sub: np.ndarray | None, x: np.ndarray,
                    z: np.ndarray, r: np.ndarray, az: np.ndarray, tested: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_ring_tests` of the classified region ``sub`` (valid points, single precision
    columns ``x``, ``z``, their range ``r`` and azimuth ``az`` from the line sweep; ``in_sub``
    its (N,) mask, None: built here): masks over ``sub``. The cloud's other returns are
    gathered and take part as returns (farthest returns, ring spread); only ``tested``
    points of ``sub`` (the ground candidates) can be curb faces."""
    m = sub.size
    occ = np.zeros(m, dtype=bool)
    face = np.zeros(m, dtype=bool)
    n = pts.shape[0]
    ring = np.asarray(ring).reshape(-1)
    if ring.size != n or m == 0:
        return occ, face
    if in_sub is None:
        in_sub = np.zeros(n, dtype=bool)
        in_sub[sub] = True
    with np.errstate(invalid="ignore"):
        s_sel = z < 0.0
        if x_min_m is not None:
            s_sel &= x >= x_min_m
    # all the region's returns take part in place (no gather of the used ones): the others
    # (z >= 0, behind x_min_m, a NaN ring) are set aside in a group of their own
    ring_in = np.take(ring, sub)          # (np.take: faster than fancy indexing)
    if ring.dtype.kind == "f":
        ok = np.isfinite(ring_in)
        s_sel &= ok
        ring_in = np.where(ok, ring_in, 0.0)
    n_in = int(np.count_nonzero(s_sel))
    # the cloud's other returns
    if 4 * (n - int(np.count_nonzero(in_sub))) < n:     # (few: test them only)
        out = np.flatnonzero(~in_sub)
        out = out[_ring_selection(pts[out], valid[out], ring[out], x_min_m)]
    else:
        out = np.flatnonzero(_ring_selection(pts, valid, ring, x_min_m) & ~in_sub)
    if n_in + out.size < 3:
        return occ, face
    fr_all = None if frame_index is None or np.asarray(frame_index).size != n else \
        np.asarray(frame_index).reshape(-1)
    xo, yo, zo = (c.astype(np.float32, copy=False) for c in _columns(pts, out))
    fr_in = None if fr_all is None else np.take(fr_all, sub)
    k_in = None
    if 4 * n_in < 3 * m:
        # many set aside (a sensor with many upward rings): gather the used ones instead
        k_in = np.flatnonzero(s_sel)
        r, az, z, ring_in, tested = (np.take(a, k_in) for a in (r, az, z, ring_in, tested))
        fr_in = None if fr_in is None else np.take(fr_in, k_in)
    parts = [_RingPart(r, az, z, ring_in, fr_in, tested=tested,
                       use=None if n_in == m or k_in is not None else s_sel),
             _RingPart(np.sqrt(xo * xo + yo * yo), None, zo, ring[out],
                       None if fr_all is None else fr_all[out], xo, yo, flagged=False)]
    flags = _ring_core(parts, config, occluders, faces)[0]
    if flags is not None:
        occ[flags[0] if k_in is None else k_in[flags[0]]] = True
        face[flags[1] if k_in is None else k_in[flags[1]]] = True
    return occ, face


def _ring_selection(pts: np.ndarray, valid: np.ndarray, ring: np.ndarray,
                    x_min_m: float | None) -> np.ndarray:
    """The returns the ring tests use: valid, below the sensor origin (z < 0), ahead of
    ``x_min_m`` (the region of interest's rear edge minus the window), a finite ring."""
    with np.errstate(invalid="ignore"):
        sel = valid & (pts[:, 2] < 0.0)
        if x_min_m is not None:
            sel &= pts[:, 0] >= x_min_m
        if ring.dtype.kind == "f":  # a float ring field: NaN rings take no part
            sel &= np.isfinite(ring)
    return sel


@dataclass
class _RingPart:
    """Returns of the ring tests, in one or more parts (the classified region, the rest):
    range ``r``, azimuth ``az`` (None: from ``x``, ``y``), ``z`` (single precision), the ring
    and source frame values; ``flagged``: this part's points are tested (``tested``: only
    these of them can be faces); ``use``: see below."""

    r: np.ndarray
    az: np.ndarray | None
    z: np.ndarray
    ring: np.ndarray
    frame: np.ndarray | None
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    tested: np.ndarray | None = None
    flagged: bool = True
    use: np.ndarray | None = None
    """None: all the part's returns take part; else only these (the others are in a group
    of their own that is never flagged and changes nothing)."""


def _ring_core(parts: list, config: GroundConfig, occluders: bool, faces: bool) -> list:
    """The occluder and face tests over the returns of ``parts`` (one grouping by (source
    frame, ring) over all parts): per part ``(occ, face)`` indices of the flagged ones among
    its returns (ascending), None for a part that is not flagged (or when there is nothing
    to test)."""
    none = [None] * len(parts)
    grps = [p.ring.astype(np.int64) for p in parts]
    g_min = min(int(g.min()) if g.size else 0 for g in grps)
    g_max = max(int(g.max()) if g.size else 0 for g in grps)
    if g_min < 0 or g_max > 4095:       # not a small ring index: renumber (all parts)
        grps = _renumber(grps)
        g_max = max(int(g.max()) if g.size else 0 for g in grps)
    if parts[0].frame is not None:
        frs = []
        for p in parts:
            fr = p.frame
            frs.append(np.nan_to_num(fr, nan=-1.0).astype(np.int64) if fr.dtype.kind == "f"
                       else fr.astype(np.int64))
        f_min = min(int(f.min()) if f.size else 0 for f in frs)
        f_max = max(int(f.max()) if f.size else 0 for f in frs)
        if f_min < 0 or f_max > 255:
            frs = _renumber(frs)
        grps = [g + (g_max + 1) * f for g, f in zip(grps, frs)]
    # the returns beyond the tested range's start give the farthest return per bin (a
    # nearer one is never farther than a tested point); all returns of the rings that
    # have such returns tell which bins have a return at all (a steep ring that meets the
    # road within the range has nothing to test and is skipped, unless the face test
    # needs every ring)
    is_far = [p.r >= config.occluder_min_range_m for p in parts]
    for f, p in zip(is_far, parts):
        if p.use is not None:
            f &= p.use
    occluders = occluders and any(bool(f.any()) for f in is_far)
    if not (occluders or faces):
        return none
    n_grp = max(int(g.max()) if g.size else 0 for g in grps) + 1
    if any(p.use is not None for p in parts):
        for g, p in zip(grps, parts):       # the returns set aside: a group of their own
            if p.use is not None:
                g[~p.use] = n_grp
        n_grp += 1
    rs = [p.r for p in parts]
    zs = [p.z for p in parts]
    azs = [p.az for p in parts]
    uses = [None] * len(parts)
    if not faces:
        ring_far = np.zeros(n_grp, dtype=bool)
        for g, f in zip(grps, is_far):
            ring_far[g[f]] = True
        for i, p in enumerate(parts):
            use = np.flatnonzero(np.take(ring_far, grps[i]))
            if use.size < grps[i].size:     # only the rings with far returns
                uses[i] = use
                grps[i], rs[i], zs[i], is_far[i] = (a[use] for a in (grps[i], rs[i], zs[i],
                                                                     is_far[i]))
                azs[i] = _atan2(p.y[use], p.x[use]) if azs[i] is None else azs[i][use]
    n_bins = 360
    cells = []
    for i, p in enumerate(parts):
        if azs[i] is None:
            azs[i] = _atan2(p.y, p.x)
        t = azs[i] + np.float32(math.pi)       # (in place: the same single precision steps)
        t *= np.float32(n_bins / (2.0 * math.pi))
        abin = t.astype(np.int64)
        np.minimum(abin, n_bins - 1, out=abin)
        abin += grps[i] * n_bins
        cells.append(abin)
    # the farthest return per (group, bin), from all used returns: the occluder's (far
    # returns only) is the same where it reaches occluder_min_range_m, else none; -1 marks
    # the bins without a return (ranges are >= 0), then 0 as no return nearer than any
    far_bin = np.full(n_grp * n_bins, -1.0, dtype=rs[0].dtype)   # (r's dtype object: the
    for c, r in zip(cells, rs):                                   # fast path of ufunc.at)
        np.maximum.at(far_bin, c, r.astype(far_bin.dtype, copy=False))
    has = far_bin >= 0
    np.maximum(far_bin, 0, out=far_bin)
    near_gap = None
    if config.occluder_gap_far:
        # no return at all in a bin between bins with returns: the rays went beyond range
        has = has.reshape(n_grp, n_bins)
        inner = (np.cumsum(has, axis=1) > 0) & (np.cumsum(has[:, ::-1], axis=1)[:, ::-1] > 0)
        gap = inner & ~has
        gh = max(int(round(config.occluder_gap_window_deg)), 0)
        near_gap = ndimage.maximum_filter1d(gap, size=2 * gh + 1, axis=1,
                                            mode="wrap").reshape(-1)

    def farthest(far, window_deg):
        """Farthest return within ±window (gaps: beyond range)."""
        half = max(int(round(window_deg)), 0)
        far = ndimage.maximum_filter1d(far.reshape(n_grp, n_bins), size=2 * half + 1,
                                       axis=1, mode="wrap").reshape(-1)
        if near_gap is not None:
            far = np.where(near_gap, np.maximum(far, config.occluder_gap_range_m), far)
        return far

    def one_line(gs, tans, n_cat=1):
        """Groups whose returns lie on one elevation (a ring; a constant or broken ring
        field spreads over more than ~1 deg: no evidence, nothing flagged). ``n_cat`` > 1:
        ``gs`` are ``group * n_cat + category`` keys, one (n_grp, n_cat) sums per key."""
        m = n_grp * n_cat
        cnt = sum(np.bincount(g, minlength=m) for g in gs).astype(np.float64)
        s1 = sum(np.bincount(g, weights=t, minlength=m) for g, t in zip(gs, tans))
        s2 = sum(np.bincount(g, weights=t.astype(np.float64) ** 2, minlength=m)
                 for g, t in zip(gs, tans))
        if n_cat > 1:
            return cnt.reshape(n_grp, n_cat), s1.reshape(n_grp, n_cat), \
                s2.reshape(n_grp, n_cat)
        return spread_ok(cnt, s1, s2)

    def spread_ok(cnt, s1, s2):
        mean = s1 / np.maximum(cnt, 1.0)
        spread = np.sqrt(np.maximum(s2 / np.maximum(cnt, 1.0) - mean ** 2, 0.0))
        return spread <= _RING_MAX_SPREAD_TAN

    empty = np.zeros(0, dtype=np.intp)
    out = [[empty, empty] if p.flagged else None for p in parts]
    tan_all = is_near = ok_far = ok_near = None
    if faces:
        tan_all = [_neg_ratio(z, r) for z, r in zip(zs, rs)]
        is_near = [r < config.face_max_range_m for r in rs]
    if occluders and faces:
        # both tests' ring statistics (far returns; near returns) from one pass over all
        # returns, keyed by group and category (1 near, 2 far, 3 both)
        keys = []
        for g, nr, f in zip(grps, is_near, is_far):
            key = g * 4
            key += nr
            key += 2 * f.view(np.uint8)
            keys.append(key)
        cnt, s1, s2 = one_line(keys, tan_all, 4)
        ok_near = spread_ok(cnt[:, 1] + cnt[:, 3], s1[:, 1] + s1[:, 3], s2[:, 1] + s2[:, 3])
        ok_far = spread_ok(cnt[:, 2] + cnt[:, 3], s1[:, 2] + s1[:, 3], s2[:, 2] + s2[:, 3])
    if occluders:
        far = farthest(np.where(far_bin >= config.occluder_min_range_m, far_bin,
                                np.float32(0.0)), config.occluder_window_deg)
        fps = [np.flatnonzero(f) for f in is_far]
        if tan_all is None:
            tan_f = [-z[fp] / np.maximum(r[fp], 1e-6) for z, r, fp in zip(zs, rs, fps)]
        else:
            tan_f = [t[fp] for t, fp in zip(tan_all, fps)]
        g_far = [g[fp] for g, fp in zip(grps, fps)]
        ok = one_line(g_far, tan_f) if ok_far is None else ok_far
        for i, p in enumerate(parts):
            if not p.flagged:
                continue
            fp, rf = fps[i], rs[i][fps[i]]
            above = (far[cells[i][fp]] - rf) * tan_f[i]
            flag = (ok[g_far[i]] & (rf <= config.occluder_max_range_m)
                    & (above > config.occluder_height_m))
            out[i][0] = fp[flag]
    if faces:
        far = farthest(far_bin, config.face_window_deg)
        # the ring statistics from the near returns; the tested ones among them
        if ok_near is None:
            nears = [np.flatnonzero(m) for m in is_near]
            ok = one_line([g[nr] for g, nr in zip(grps, nears)],
                          [t[nr] for t, nr in zip(tan_all, nears)])
        else:
            ok = ok_near
        # the farthest return of each (group, bin), NaN in the groups with no one line: one
        # gather per return gives both (NaN fails the comparisons below)
        far = np.where(np.repeat(ok, n_bins), far, np.float32(np.nan))
        for i, p in enumerate(parts):
            if not p.flagged:
                continue
            # (over all the part's returns: most are tested, cheaper than gathering them)
            m = is_near[i] & p.tested if p.tested is not None else is_near[i].copy()
            if p.use is not None:
                m &= p.use
            above = np.take(far, cells[i])
            above -= rs[i]
            above *= tan_all[i]
            m &= above >= config.face_min_m
            m &= above <= config.face_max_m
            out[i][1] = np.flatnonzero(m)
    for i, use in enumerate(uses):      # back to all the part's returns
        if use is not None and out[i] is not None:
            out[i] = [use[o] for o in out[i]]
    return out


def _neg_ratio(z: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``-z / max(r, 1e-6)`` (the tangent of a return's depression), with one temporary."""
    t = np.maximum(r, 1e-6)
    np.divide(z, t, out=t)
    return np.negative(t, out=t)


def _renumber(arrays: list) -> list:
    """Consecutive indices 0..K-1 of the values of all ``arrays`` together."""
    inv = np.unique(np.concatenate(arrays), return_inverse=True)[1].reshape(-1)
    return np.split(inv, np.cumsum([a.size for a in arrays])[:-1])


def _as_points(points: np.ndarray) -> np.ndarray:
    """(N, 3) view of ``points`` in its own floating precision (other dtypes: float64)."""
    pts = np.asarray(points)
    if pts.dtype == np.float32:
        # numpy's own dtype object (an equal one, e.g. from a structured field or a pickle,
        # takes the slow path of ``np.maximum.at``: ~50x slower)
        pts = pts.view(np.float32)
    elif pts.dtype == np.float64:
        pts = pts.view(np.float64)
    else:
        pts = pts.astype(np.float64)
    return pts.reshape(-1, 3)


def _column_major(pts: np.ndarray) -> np.ndarray:
    """(N, 3) ``pts`` with contiguous columns (a view when they are already: the node's
    clouds; else one copy per coordinate). Every per-coordinate pass over the cloud (the
    validity and region masks, the lane cut, the ring selection, the gathers of the region's
    and the other returns) reads one contiguous column instead of every third value: the
    detection of a 140,000-point cloud ~15 % faster; the values and results are the same
    (only element-wise operations and gathers read ``pts``)."""
    if pts.flags.f_contiguous:
        return pts
    cols = np.empty((3, pts.shape[0]), dtype=pts.dtype)
    for k in range(3):
        cols[k] = pts[:, k]
    return cols.T


def _columns(pts: np.ndarray, idx: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of the points ``idx`` of (N, 3) ``pts`` (None: all) as contiguous arrays in
    the points' precision (float32 or float64); always copies (column-major ``pts`` has
    contiguous columns, which the callers must not get as views)."""
    if idx is None:
        return tuple(pts[:, k].copy() for k in range(3))
    return tuple(np.take(pts[:, k], idx) for k in range(3))   # (faster than pts[idx, k])


def _polar(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal range and azimuth in the columns' precision (single precision: the fast
    ``sqrt`` / :func:`_atan2`; double: ``hypot`` / ``arctan2``)."""
    if x.dtype == np.float32:
        r = x * x                  # (in place: the same single precision steps)
        r += y * y
        return np.sqrt(r, out=r), _atan2(y, x)
    return np.hypot(x, y), np.arctan2(y, x)


def _atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``arctan2(y, x)`` in single precision, from numpy's ``arctan`` of ``y / x`` (its
    float32 ``arctan`` is several times faster than ``arctan2``) and the quadrant; in
    [-pi, pi], 0 at the origin. Agrees with ``np.arctan2`` to ~1e-7 rad."""
    y = np.asarray(y, dtype=np.float32)
    x = np.asarray(x, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = y / x
        np.arctan(a, out=a)
    # the quadrant by arithmetic (boolean-indexed updates cost twice the arctan itself):
    # + pi (the sign of y) where x < 0, + 0 elsewhere
    corr = np.copysign(np.float32(math.pi), y)
    corr *= x < 0
    a += corr
    zero = x == 0
    if zero.any():   # y / 0: +-pi/2 from arctan(+-inf); the origin (0/0) is 0
        a[zero] = np.where(y[zero] == 0, np.float32(0.0),
                           np.copysign(np.float32(0.5 * math.pi), y[zero]))
    return a


_UNIFORM = np.zeros(0)


def _uniform(n: int) -> np.ndarray:
    """``np.random.default_rng(0).random(n)`` (the fit subsample's fixed draws), from one
    cached stream: the first ``n`` draws of a generator are those of a longer call."""
    global _UNIFORM
    if _UNIFORM.size < n:
        _UNIFORM = np.random.default_rng(0).random(max(n, 2 * _UNIFORM.size, 1 << 17))
        _UNIFORM.setflags(write=False)
    return _UNIFORM[:n]


_UNIFORM_ORDER = np.zeros(0, dtype=np.intp)


def _uniform_below(n: int, t: float) -> np.ndarray:
    """``np.flatnonzero(_uniform(n) < t)`` (in some order), from the cached stream's sorted
    order: no pass over ``n`` draws when few are below ``t``."""
    global _UNIFORM_ORDER
    u = _uniform(n)
    if _UNIFORM_ORDER.size != _UNIFORM.size:
        _UNIFORM_ORDER = np.argsort(_UNIFORM, kind="stable")
        _UNIFORM_ORDER.setflags(write=False)
    k = int(np.searchsorted(_UNIFORM, t, side="left", sorter=_UNIFORM_ORDER))
    if 4 * k > n:        # many: the direct comparison is cheaper
        return np.flatnonzero(u < t)
    sel = _UNIFORM_ORDER[:k]
    return sel[sel < n]


def _band_index(r: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Distance band of every range: ``searchsorted(edges, r, 'right') - 1`` clipped to the
    bands, as a sum of comparisons with the inner edges (small int: cheap to sort)."""
    n_bands = edges.size - 1
    band = np.zeros(r.shape, dtype=np.int8 if n_bands < 127 else np.int32)
    for e in edges[1:-1]:
        band += r >= r.dtype.type(e)
    return band


def _column_points(x: np.ndarray, y: np.ndarray, height: np.ndarray, cand: np.ndarray,
                   config: GroundConfig) -> np.ndarray:
    """The column test of :func:`local_structure_points` (``step_height_m`` off): ground
    candidates whose ``step_cell_m`` cell holds at least two points more than
    ``column_height_m`` above the candidates' band (``ground_tolerance_m``) and below
    ``column_top_m``. With ``column_relative`` a candidate below the road line also counts
    the points more than that above itself, when its cell holds at least one point above
    the band. Cells cover ``|x|, |y| < step_extent_m``."""
    out = np.zeros(x.size, dtype=bool)
    if x.size == 0:
        return out
    cell, ext = config.step_cell_m, config.step_extent_m
    n_side = int(math.ceil(2.0 * ext / cell))
    ft = x.dtype.type
    fx = x + ft(ext)               # (in place: the same single precision steps)
    fx /= ft(cell)
    fy = y + ft(ext)
    fy /= ft(cell)
    rise = config.ground_tolerance_m + config.column_height_m
    with np.errstate(invalid="ignore"):
        inside = None           # (the usual case: the region of interest is inside)
        if not (fx.min() >= 0 and fx.max() < n_side and fy.min() >= 0 and fy.max() < n_side):
            inside = (fx >= 0) & (fx < n_side) & (fy >= 0) & (fy < n_side)
        high = (height > rise) & (height < config.column_top_m)
        if inside is not None:
            high &= inside
        hi_idx = np.flatnonzero(high)
        if hi_idx.size == 0:
            return out
        # cell indices (truncation is floor for these non-negative values) within the
        # raised points' bounding cells (not the whole extent's grid)
        ix = fx.astype(np.intp)
        iy = fy.astype(np.intp)
    rx, ry = ix[hi_idx], iy[hi_idx]
    x0, y0 = int(rx.min()), int(ry.min())
    nxb, w = int(rx.max()) - x0 + 1, int(ry.max()) - y0 + 1
    ix -= x0
    iy -= y0
    in_box = (ix >= 0) & (ix < nxb) & (iy >= 0) & (iy < w)
    if inside is not None:
        in_box &= inside
    ix *= w
    ix += iy
    flat_all = ix                           # every point's cell in the box; others: a
    flat_all[~in_box] = nxb * w             # spare cell without raised points
    n_cells = nxb * w + 1
    n_high = np.bincount(flat_all[hi_idx], minlength=n_cells)
    c_all = np.take(n_high, flat_all)       # raised points in each point's cell
    out = cand & (c_all >= 2)
    if config.column_relative:
        # a candidate below the road line under one raised point: a second point more
        # than `rise` above the candidate itself (the highest other point of its cell up
        # to the band's top) makes the column
        with np.errstate(invalid="ignore"):
            one = c_all == 1
            t1 = np.flatnonzero(cand & one & (height < 0))
        if t1.size:
            # the highest low point of these candidates' cells only
            want = np.zeros(n_cells, dtype=bool)
            want[flat_all[t1]] = True
            want[-1] = False
            with np.errstate(invalid="ignore"):
                li = np.flatnonzero(one & (height <= rise))   # (cells with one raised)
            li = li[np.take(want, np.take(flat_all, li))]
            hl = height[li]
            low_max = np.full(n_cells, -np.inf, dtype=hl.dtype)   # (hl's dtype object:
            np.maximum.at(low_max, flat_all[li], hl)             # ufunc.at's fast path)
            out[t1] = low_max[flat_all[t1]] > height[t1] + rise
    return out


def local_structure_points(xy: np.ndarray, z: np.ndarray, candidates: np.ndarray,
                           cell_m: float, extent_m: float, step_m: float = 0.0,
                           column_m: float = 0.3, neighbourhood: int = 3,
                           cand_top: float = 0.2) -> np.ndarray:
    """Ground candidates that lie on local vertical structure, from a fine 2-D grid.

    - column (``column_m > 0``): the candidate's own ``cell_m`` cell holds at least two
      points more than ``column_m`` above the candidates' highest level ``cand_top``
      (z being heights above the road): the foot of a wall, a pole, a car side (a vertical
      surface puts the returns of several rings into the same column), which the
      road line's tolerance would otherwise accept;
    - step (``step_m > 0``): the candidate is more than ``step_m`` above the lowest point
      of the ``neighbourhood`` x ``neighbourhood`` cells around it (off by default: it
      also takes the first decimetres of a sidewalk behind a curb).
    Cells cover ``|x|, |y| < extent_m``. Non-finite z (e.g. excluded points) is ignored.
    """
    xy = np.asarray(xy, dtype=float)
    z_all = np.asarray(z, dtype=float)
    out = np.zeros(z_all.shape[0], dtype=bool)
    n_side = int(math.ceil(2.0 * extent_m / cell_m))
    with np.errstate(invalid="ignore"):
        ix = np.floor((xy[:, 0] + extent_m) / cell_m)
        iy = np.floor((xy[:, 1] + extent_m) / cell_m)
        ok = (ix >= 0) & (ix < n_side) & (iy >= 0) & (iy < n_side) & np.isfinite(z_all)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    flat = ix[idx].astype(np.int64) * n_side + iy[idx].astype(np.int64)
    z = z_all[idx]
    flag = np.zeros(idx.size, dtype=bool)
    if column_m > 0.0:
        # a column: at least two points more than column_m above the candidates' band
        # (candidates are at most ground_tol above the road; z are heights)
        raised = np.bincount(flat[z > cand_top + column_m], minlength=n_side * n_side)
        flag |= raised[flat] >= 2
    if step_m > 0.0:
        cell_min = np.full(n_side * n_side, np.inf)
        np.minimum.at(cell_min, flat, z)
        if neighbourhood > 1:
            cell_min = ndimage.minimum_filter(cell_min.reshape(n_side, n_side),
                                              size=neighbourhood, mode="constant",
                                              cval=np.inf).reshape(-1)
        flag |= z - cell_min[flat] > step_m
    out[idx] = flag & candidates[idx]
    return out


def line_sweep_ground(
    points: np.ndarray, config: GroundConfig, reflectance: np.ndarray | None = None,
    valid: np.ndarray | None = None, sensor_height_m: float | None = None,
    start_tan: float | None = None,
) -> GroundResult:
    """Polar line-sweep histogram per azimuth sector and chained distance band.

    ``start_tan``: the road's pitch (tan, along +x) under the vehicle in the cloud's frame
    (from the own-lane fit; None: level), where ``config.level_start`` holds the first
    band's lines.
    """
    pts = _as_points(points)
    n = pts.shape[0]
    if valid is None:
        valid = finite_rows(pts)
    h = config.sensor_height_m if sensor_height_m is None else float(sensor_height_m)
    vidx = np.flatnonzero(valid)
    sub = None if vidx.size == n else vidx
    bright = None
    if config.use_reflectance and reflectance is not None:
        refl = np.asarray(reflectance, dtype=float).reshape(-1)
        bright = np.nan_to_num(refl if sub is None else refl[sub], nan=0.0) \
            > config.reflectance_threshold
    res = _line_sweep(*_columns(pts, sub), config, bright, h, start_tan)
    height = np.full(n, np.nan, dtype=res.height_m.dtype)
    is_ground = np.zeros(n, dtype=bool)
    height[vidx] = res.height_m
    is_ground[vidx] = res.is_ground
    res.is_ground, res.height_m, res.valid = is_ground, height, valid
    return res


def _line_sweep(x: np.ndarray, y: np.ndarray, z: np.ndarray, config: GroundConfig,
                bright: np.ndarray | None, h: float, start_tan: float | None,
                polar: tuple[np.ndarray, np.ndarray] | None = None) -> GroundResult:
    """:func:`line_sweep_ground` of valid points given as contiguous columns; the result's
    arrays are over these points. Single precision columns are worked in single precision
    (the node's clouds: faster), double precision ones in double precision.
    ``polar``: the points' range and azimuth (:func:`_polar`) when the caller has them."""
    n = x.size
    edges = np.asarray(config.band_edges_m, dtype=float)
    n_bands = edges.size - 1
    n_sectors = max(1, int(math.ceil(360.0 / config.sector_deg - 1e-9)))
    theta_min = math.radians(config.pitch_min_deg)
    step = math.radians(config.pitch_step_deg)
    n_bins = int(math.floor((config.pitch_max_deg - config.pitch_min_deg)
                            / config.pitch_step_deg + 1e-9)) + 1
    theta_bins = theta_min + step * np.arange(n_bins)
    tan_bins = np.tan(theta_bins)

    tan_pitch = np.zeros((n_sectors, n_bands))
    z0 = np.zeros((n_sectors, n_bands))
    support = np.zeros((n_sectors, n_bands), dtype=np.int64)
    if n == 0:
        return GroundResult(np.zeros(0, dtype=bool), np.zeros(0, dtype=x.dtype),
                            np.zeros(0, dtype=bool), h, "line_sweep",
                            {"tan_pitch": tan_pitch, "z0": z0, "support": support})
    ft = x.dtype.type
    r, az = _polar(x, y) if polar is None else polar
    sec_f = az + ft(math.pi)             # (in place: the same single precision steps)
    sec_f /= ft(2.0 * math.pi)
    sec_f *= n_sectors
    sector = sec_f.astype(np.intp)
    np.minimum(sector, n_sectors - 1, out=sector)
    band = _band_index(r, edges)

    # fit on a random subsample (fixed seed: deterministic) of the dense near range;
    # far bands keep every point (a stride would alias with the ring order of an
    # organised cloud and drop whole rings)
    near = r < config.fit_dense_range_m
    n_near = int(np.count_nonzero(near))
    budget = max(config.fit_max_points - (n - n_near), config.fit_max_points // 4)
    if n_near > budget:
        keep_fit = ~near
        keep_fit[_uniform_below(n, budget / n_near)] = True   # (_uniform(n) < the rate)
        fit = np.flatnonzero(keep_fit)
        order = fit[np.argsort(band[fit], kind="stable")]   # small ints: a radix sort
    else:
        order = np.argsort(band, kind="stable")
    band_o = np.take(band, order)
    bounds = np.searchsorted(band_o, np.arange(n_bands + 1))
    # the fit points in band order: each band's points are a slice
    s_all, r_all, z_all = (np.take(a, order) for a in (sector, r, z))
    az_all = np.take(az, order)
    bright_all = None if bright is None else bright[order]
    half_w = 0.5 * config.band_m
    max_change = math.radians(config.max_pitch_change_deg)
    prefilter_growth = math.tan(math.radians(config.prefilter_slope_deg))
    # per sector, lines are swept through an anchor: the end of the last band whose own
    # fit was trusted (initially the ground point under the origin, (0, -h))
    anchor_r = np.zeros(n_sectors)
    anchor_z = np.full(n_sectors, -h)
    # the road under the vehicle is level in its frame (the vehicle stands on it): with
    # ``level_start`` the first band's line is held to the pitch window around level, like
    # any later band around its predecessor (a car face's ring next to a bumper scanner is
    # no road); ``has_road``: the sector had a trusted line
    anchored = np.full(n_sectors, bool(config.level_start))
    has_road = np.zeros(n_sectors, dtype=bool)
    tan_prev = np.zeros(n_sectors)
    if config.level_start and start_tan is not None:
        # the lane's pitch seen along each sector's centre azimuth
        centre = (np.arange(n_sectors) + 0.5) * (2.0 * math.pi / n_sectors) - math.pi
        tan_prev = start_tan * np.cos(centre)
    all_rows = np.arange(n_sectors)
    # the sector and its ±neighbour_sectors neighbours (wrapping), one row per offset
    nbr = (all_rows[None, :] + np.arange(-config.neighbour_sectors,
                                         config.neighbour_sectors + 1)[:, None]) % n_sectors
    arcs = np.full((n_sectors, n_bands, 4), np.nan)
    sector_span = None
    if config.compact_max_coverage > 0.0:
        # azimuth span the sensor covers in each sector (a forward scanner's edge sectors)
        smin = np.full(n_sectors, np.inf)
        smax = np.full(n_sectors, -np.inf)
        np.minimum.at(smin, s_all, az_all)
        np.maximum.at(smax, s_all, az_all)
        sector_span = np.where(np.isfinite(smax - smin), smax - smin, 0.0)
    for k in range(n_bands):
        r_k = edges[k]
        sl = slice(bounds[k], bounds[k + 1])
        s = s_all[sl]
        dr_true = r_all[sl] - anchor_r.astype(ft)[s]
        dr = np.maximum(dr_true, ft(0.5))
        dz = z_all[sl] - anchor_z.astype(ft)[s]
        # height pre-filter: relative to the road line continued from the anchor
        keep = ((dz - dr * tan_prev.astype(ft)[s])
                < config.prefilter_height_m + dr * prefilter_growth)
        if bright_all is not None:
            keep |= bright_all[sl]
        s, dr, dr_true, dz = s[keep], dr[keep], dr_true[keep], dz[keep]
        off = np.zeros(n_sectors)
        sec_r = np.zeros(n_sectors)
        best_tan = tan_prev.copy()
        sup = np.zeros(n_sectors, dtype=np.int64)
        trusted = np.zeros(n_sectors, dtype=bool)
        if s.size:
            counts = _sweep_histogram(s, dr, dz, half_w, theta_min, step, n_bins, n_sectors)
            # counts of the sector and its ±N neighbours: only a sector without any road yet
            # borrows their line (with level_start every sector is anchored: none does)
            nb = None if anchored.all() else counts[nbr].sum(axis=0)
            theta_prev = np.arctan(tan_prev)
            # the road's pitch changes slowly: only lines near the previous band's pitch
            outside = np.abs(theta_bins[None, :] - theta_prev[:, None]) > max_change
            outside &= anchored[:, None]
            counts[outside] = -1
            if nb is not None:
                nb[outside] = -1
            if config.lowest_line_fraction > 0.0 and r_k >= config.lowest_line_min_range_m:
                best = _lowest_plateau(counts, config.lowest_line_fraction,
                                       config.min_support)
            else:
                best = _plateau_centre(counts)
            sup = np.maximum(counts[all_rows, best], 0)
            sec_off, sec_tan, sec_r, sec_spread = _refine(s, dr_true, dz, tan_bins[best],
                                                          half_w, n_sectors)
            trusted = sup >= config.min_support
            # a line resting on one ring (inliers at one distance) cannot tell a grade
            # change from the face of an object: it may bend only a little
            one_ring = sec_spread < config.ring_spread_m
            bend = np.abs(np.arctan(sec_tan) - np.arctan(tan_prev))
            ring_bad = trusted & one_ring & has_road & (
                bend > math.radians(config.ring_max_change_deg))
            if config.level_start:
                # before any road: a one-ring line may leave the level road under the
                # vehicle by at most level_ring_rise_m at its ring (a sidewalk ring: yes;
                # the face of a car next to a bumper scanner: no)
                rise = np.abs(sec_off + sec_r * (sec_tan - tan_prev))
                ring_bad |= (trusted & one_ring & ~has_road
                             & (rise > config.level_ring_rise_m))
            sec_tan = np.where(ring_bad, tan_prev, sec_tan)
            sec_off = np.where(ring_bad, 0.0, sec_off)
            trusted &= ~ring_bad
            # unsupported: continue the sector's own road line; a sector without any road
            # yet borrows its neighbours' line
            unsupported = tan_prev
            if nb is not None:
                nb_best = _plateau_centre(nb)
                nb_use = (nb[all_rows, nb_best] >= config.min_support) & ~anchored
                unsupported = np.where(nb_use, tan_bins[nb_best], tan_prev)
            best_tan = np.where(trusted, sec_tan, unsupported)
            off = np.where(trusted, sec_off, 0.0)
            # a sector whose road ends far from its neighbours' (an object's lowest ring
            # taken for road) takes the neighbours' median height instead
            best_tan, off, trusted = _sector_outliers(
                anchor_r, anchor_z, off, best_tan, trusted, edges[k + 1],
                config.neighbour_sectors, config.sector_outlier_deg, nbr)
        if config.compact_max_coverage > 0.0 and r_k >= config.compact_min_range_m and s.size:
            # a far line resting on a short arc (a car's ring) rather than on a ring
            # across the sector is no road: continue the road, mark the arc
            az_b = az_all[sl][keep]
            inl = trusted[s] & (np.abs(dz - (off[s] + dr_true * best_tan[s])) <= half_w)
            amin = np.full(n_sectors, np.inf)
            amax = np.full(n_sectors, -np.inf)
            np.minimum.at(amin, s[inl], az_b[inl])
            np.maximum.at(amax, s[inl], az_b[inl])
            cover = (amax - amin) / np.maximum(sector_span, 1e-6)
            compact = trusted & (cover < config.compact_max_coverage)
            if compact.any():
                rr = r_all[sl][keep]
                rmin = np.full(n_sectors, np.inf)
                rmax = np.full(n_sectors, -np.inf)
                np.minimum.at(rmin, s[inl], rr[inl])
                np.maximum.at(rmax, s[inl], rr[inl])
                arcs[compact, k] = np.stack([amin, amax, rmin, rmax], 1)[compact]
                best_tan = np.where(compact, tan_prev, best_tan)
                off = np.where(compact, 0.0, off)
                trusted = trusted & ~compact
        z0[:, k] = anchor_z + off + (r_k - anchor_r) * best_tan
        tan_pitch[:, k] = best_tan
        support[:, k] = sup
        # next anchor: the line at its inliers' mean distance (where data supports it;
        # extrapolating a one-ring band to its far edge would bend the next band)
        new_r = np.maximum(anchor_r + sec_r, r_k)
        anchor_z = np.where(trusted, z0[:, k] + (new_r - r_k) * best_tan, anchor_z)
        anchor_r = np.where(trusted, new_r, anchor_r)
        anchored |= trusted
        has_road |= trusted
        tan_prev = best_tan

    # road height under every point from its sector's piecewise-linear profile
    sb = sector * n_bands
    sb += band
    # z - (z0[sb] + (r - edge[band]) * tan[sb]), in place (the same single precision steps)
    hv = r - np.take(edges.astype(ft), band)
    hv *= np.take(tan_pitch.astype(ft), sb)
    hv += np.take(z0.astype(ft), sb)
    np.subtract(z, hv, out=hv)
    if np.isfinite(arcs[..., 0]).any():
        arc = arcs.reshape(-1, 4)[sb]
        on_arc = ((az >= arc[:, 0] - 1e-3) & (az <= arc[:, 1] + 1e-3)
                  & (r >= arc[:, 2] - 0.3) & (r <= arc[:, 3] + 0.3)
                  & (np.abs(hv) <= config.ground_tolerance_m))
        hv = np.where(on_arc, np.maximum(hv, config.ground_tolerance_m + 0.01), hv)
    return GroundResult(hv <= config.ground_tolerance_m, hv, np.ones(n, dtype=bool), h,
                        "line_sweep", {"tan_pitch": tan_pitch, "z0": z0, "support": support})


def _sweep_histogram(s, dr, dz, half_w, theta_min, step, n_bins, n_sectors) -> np.ndarray:
    """Counts (S, n_bins): points within ``±half_w`` (vertical) of each swept line.

    A point at ``(dr, dz)`` from the origin lies in the band of the line with slope
    ``tan θ`` when ``tan θ ∈ [(dz − w)/dr, (dz + w)/dr]``: an interval of pitch bins.
    Each point adds +1 at its first bin and −1 past its last; a cumulative sum over
    the bins gives every line's count (O(N + S·bins), no per-line pass over points).
    Works in the precision of ``dr``/``dz``, in place.
    """
    lo = dz - half_w
    np.divide(lo, dr, out=lo)
    np.arctan(lo, out=lo)
    np.subtract(lo, theta_min, out=lo)
    np.divide(lo, step, out=lo)
    np.ceil(lo, out=lo)
    hi = dz + half_w
    np.divide(hi, dr, out=hi)
    np.arctan(hi, out=hi)
    np.subtract(hi, theta_min, out=hi)
    np.divide(hi, step, out=hi)
    np.floor(hi, out=hi)
    ok = (hi >= 0) & (lo <= n_bins - 1) & (lo <= hi)
    # (hi >= 0 and lo <= n_bins - 1 hold already: clip the other side only)
    width = n_bins + 1
    base = s[ok] * width
    first = base + np.maximum(lo[ok], 0).astype(np.int64)
    past = base + np.minimum(hi[ok], n_bins - 1).astype(np.int64)
    past += 1
    diff = np.bincount(first, minlength=n_sectors * width)
    diff -= np.bincount(past, minlength=n_sectors * width)
    # every row's entries sum to 0 (a point's +1 and -1 lie in its own row, ``past`` <= its
    # last column): one flat running sum is the rows' running sums (and cheaper)
    return np.cumsum(diff).reshape(n_sectors, width)[:, :n_bins]


def _sector_outliers(anchor_r, anchor_z, off, tan, trusted, r_end, nb, max_dev_deg,
                     nbr=None):
    """Replace sector lines whose pitch deviates from the median pitch of the trusted
    sectors within ``±nb`` by more than ``max_dev_deg`` (an object's lowest ring taken
    for road tilts one sector; a real slope or roll tilts its neighbours alike). The
    replaced sector takes the median pitch from its anchor and becomes untrusted (its
    anchor does not move)."""
    if nb < 1:
        return tan, off, trusted
    if nbr is None:
        sec = np.arange(tan.size)
        nbr = (sec[None, :] + np.arange(-nb, nb + 1)[:, None]) % tan.size
    win = np.where(trusted, tan, np.nan)[nbr]     # (2 nb + 1, S)
    n_ok = np.sum(np.isfinite(win), axis=0)
    # median of the finite entries per sector (NaN sorts last)
    srt = np.sort(win, axis=0)
    lo = np.maximum((n_ok - 1) // 2, 0)     # both below the window's length
    hi = n_ok // 2
    cols = np.arange(win.shape[1])
    med = 0.5 * (srt[lo, cols] + srt[hi, cols])
    bad = trusted & (n_ok >= 3) & (np.abs(np.arctan(tan) - np.arctan(med))
                                   > math.radians(max_dev_deg))
    if not bad.any():
        return tan, off, trusted
    tan = np.where(bad, med, tan)
    off = np.where(bad, 0.0, off)
    return tan, off, trusted & ~bad


def _lowest_plateau(counts: np.ndarray, fraction: float, min_support: int) -> np.ndarray:
    """Per row, the plateau centre of the lowest-pitch run of bins whose count reaches
    ``max(fraction * row max, min_support)`` (rows without such a bin: the usual
    :func:`_plateau_centre`). Within that run, the middle of its maximal counts."""
    mx = counts.max(axis=1, keepdims=True)
    thr = np.maximum(fraction * mx, min_support)
    ok = counts >= thr
    has = ok.any(axis=1)
    i0 = np.argmax(ok, axis=1)
    n_bins = counts.shape[1]
    idx = np.arange(n_bins)[None, :]
    # the run of qualifying bins starting at i0
    after = ~ok & (idx > i0[:, None])
    i1 = np.where(after.any(axis=1), np.argmax(after, axis=1), n_bins)
    in_run = (idx >= i0[:, None]) & (idx < i1[:, None])
    masked = np.where(in_run, counts, -1)
    centre = _plateau_centre(masked)
    return np.where(has, centre, _plateau_centre(counts))


def _plateau_centre(counts: np.ndarray) -> np.ndarray:
    """Per row, the middle bin of the run of maximal counts.

    A single ring of points supports a whole interval of pitches equally; its middle
    (not its first bin) is the line through the ring's centre.
    """
    mx = counts.max(axis=1, keepdims=True)
    at_max = counts == mx
    first = np.argmax(at_max, axis=1)
    last = counts.shape[1] - 1 - np.argmax(at_max[:, ::-1], axis=1)
    centre = (first + last) // 2
    # two separate maxima: the centre may not be one; then keep the first
    ok = at_max[np.arange(counts.shape[0]), centre]
    return np.where(ok, centre, first)


def _refine(s, dr, dz, tan0, half_w, n_sectors, min_var=1.0
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares road line ``dz = a + b dr`` over the inliers of each sector's line.

    Inliers are the points within ``±half_w`` of ``dz = tan0 dr``. With at least 3
    inliers spread over >= 1 m in ``dr`` both offset and slope are fitted (so a curb or
    a grade change re-anchors the profile); otherwise only the slope (through the
    origin); with no inliers ``(0, tan0)``. The offset stays within ``±half_w``.
    Also returns the inliers' mean ``dr`` (where the line is best determined).
    """
    inl = np.abs(dz - dr * tan0[s]) <= half_w
    si, x, y = s[inl], dr[inl], dz[inl]
    n = np.bincount(si, minlength=n_sectors).astype(float)
    sx = np.bincount(si, weights=x, minlength=n_sectors)
    sy = np.bincount(si, weights=y, minlength=n_sectors)
    sxx = np.bincount(si, weights=x * x, minlength=n_sectors)
    sxy = np.bincount(si, weights=x * y, minlength=n_sectors)
    off = np.zeros(n_sectors)
    slope = tan0.astype(float).copy()
    through = sxx > 0
    slope[through] = sxy[through] / sxx[through]
    det = n * sxx - sx * sx
    two = (n >= 3) & (det >= n * n * min_var)
    slope[two] = (n[two] * sxy[two] - sx[two] * sy[two]) / det[two]
    off[two] = (sy[two] - slope[two] * sx[two]) / n[two]
    off = np.minimum(np.maximum(off, -half_w), half_w)
    mean_dr = np.divide(sx, n, out=np.zeros(n_sectors), where=n > 0)
    var_dr = np.divide(sxx, n, out=np.zeros(n_sectors), where=n > 0) - mean_dr ** 2
    return off, slope, mean_dr, np.sqrt(np.maximum(var_dr, 0.0))


def zvar_ground(
    points: np.ndarray, config: GroundConfig, valid: np.ndarray | None = None,
    sensor_height_m: float | None = None,
) -> GroundResult:
    """z-variance occupancy grid ground removal (METHODS.md section 3).

    A cell (``zvar_cell_m`` square) is ground when the standard deviation of its
    points' z is below ``zvar_max_std_m`` and its mean z is at most
    ``zvar_max_step_m`` above the lowest cell mean within ``zvar_neighbourhood_m``
    (so flat car roofs are not ground). The local road level is the lowest ground-cell
    mean in the neighbourhood; heights are measured from it (cells with no ground
    cell near fall back to ``-sensor_height_m``).
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    n = pts.shape[0]
    if valid is None:
        valid = finite_rows(pts)
    h = config.sensor_height_m if sensor_height_m is None else float(sensor_height_m)
    height = np.full(n, np.nan)
    is_ground = np.zeros(n, dtype=bool)
    vidx = np.flatnonzero(valid)
    if vidx.size == 0:
        return GroundResult(is_ground, height, valid, h, "zvar")
    p = pts[vidx]
    c = config.zvar_cell_m
    ij = np.floor(p[:, :2] / c).astype(np.int64)
    ij0 = ij.min(axis=0)
    ij -= ij0
    shape = tuple(int(v) + 1 for v in ij.max(axis=0))
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    m = shape[0] * shape[1]
    cnt = np.bincount(flat, minlength=m).astype(float)
    sz = np.bincount(flat, weights=p[:, 2], minlength=m)
    szz = np.bincount(flat, weights=p[:, 2] ** 2, minlength=m)
    occupied = cnt > 0
    mean = np.full(m, np.inf)
    mean[occupied] = sz[occupied] / cnt[occupied]
    var = np.full(m, np.inf)
    var[occupied] = np.maximum(szz[occupied] / cnt[occupied] - mean[occupied] ** 2, 0.0)
    size = max(3, int(round(config.zvar_neighbourhood_m / c)) | 1)
    mean2 = mean.reshape(shape)
    low = ndimage.minimum_filter(mean2, size=size, mode="constant", cval=np.inf).ravel()
    flat_cell = occupied & (var <= config.zvar_max_std_m ** 2)
    with np.errstate(invalid="ignore"):  # empty cells: inf - inf
        ground_cell = flat_cell & (mean - low <= config.zvar_max_step_m)
    gmean = np.where(ground_cell, mean, np.inf).reshape(shape)
    level = ndimage.minimum_filter(gmean, size=size, mode="constant", cval=np.inf).ravel()
    level = np.where(np.isfinite(level), level, -h)
    # a ground cell's own level is its mean
    level = np.where(ground_cell, mean, level)
    hv = p[:, 2] - level[flat]
    height[vidx] = hv
    is_ground[vidx] = ground_cell[flat] | (hv <= config.ground_tolerance_m * 0.5)
    return GroundResult(is_ground, height, valid, h, "zvar",
                        {"cell_m": c, "n_ground_cells": int(np.count_nonzero(ground_cell))})
