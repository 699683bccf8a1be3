"""Obstacle detection on a (fused) vehicle-frame cloud: METHODS.md section 2.

Steps after motion correction and temporal fusion (done upstream):

3. road points: :mod:`lidar_registration.ground` (line-sweep histogram or z-variance);
4. 2.5D elevation grid: cells of ``cell_length_m`` (x) by ``cell_width_m`` (y),
   ``range_ahead_m`` ahead and ``±lateral_m`` sideways (``mode="360"`` also covers
   ``range_behind_m`` behind, for spinning sensors); each cell keeps the maximum
   height above the road and the count of non-ground points. A cell is an obstacle
   cell when its count is at least the density threshold, scaled with the number of
   fused frames (``density_threshold`` at ``density_reference_frames``) and falling
   with range beyond ``density_range_m`` (fewer returns per cell far away), and its
   maximum height is below ``max_height_m``: a cell whose points rise continuously
   past ``max_height_m`` (points in the ``tall_band_m`` below it and above it: walls,
   poles, trees) is not an obstacle cell, while points above ``max_height_m`` over a
   gap (a tunnel ceiling or canopy over a car) are overhead structure and ignored, so
   a car under an underpass stays visible;
5. 8-connected components of obstacle cells (``scipy.ndimage.label``); cells without
   any point next to obstacle cells bridge them (``gap_fill_cells``: a sparse sensor
   leaves empty cells between its rings on one car roof; observed free cells, with
   road points, never bridge, so a pedestrian next to a pole stays two objects; with
   ``gap_fill_shadow_deg`` only unobserved cells in an obstacle's shadow bridge);
6. filtering: objects of at most ``max_width_m`` by ``max_length_m`` and at least
   ``min_cells`` cells, each reported as an oriented bounding box (minimum-area
   rectangle of its points, searched over ``box_angle_steps`` orientations) with its
   height. Poles, barriers and building parts small enough are kept as objects, as in
   the method; façades and long walls are filtered as too large.

The grid labels (for ``nav_msgs/OccupancyGrid``): ``-1`` no point, ``0`` points but
no obstacle, ``50`` obstacle cell of a rejected (too large / too small) component,
``100`` obstacle cell of a reported object.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from lidar_registration.arrays import finite_rows
from lidar_registration.ground import (
    GroundConfig,
    GroundResult,
    _as_points,
    _column_major,
    _columns,
    classify_subset,
)
from lidar_registration.tracking import TrackingConfig

__all__ = [
    "GRID_FREE",
    "GRID_OBJECT",
    "GRID_REJECTED",
    "GRID_UNKNOWN",
    "Detection",
    "ObstacleDetectionConfig",
    "density_threshold_for",
    "detect_obstacles",
]

_LOG = logging.getLogger(__name__)

GRID_UNKNOWN = -1
GRID_FREE = 0
GRID_REJECTED = 50
GRID_OBJECT = 100

MODES = ("forward", "360")


@dataclass(frozen=True)
class ObstacleDetectionConfig:
    """Parameters of the ``obstacle_detection`` node (one YAML section per sub-config)."""

    mode: str = "forward"
    """``forward`` (grid ahead of the vehicle) or ``360`` (also behind: spinning sensors)."""
    cell_length_m: float = 0.6
    """Cell size along x (driving direction)."""
    cell_width_m: float = 0.4
    """Cell size along y (sideways)."""
    range_ahead_m: float = 50.0
    range_behind_m: float = 50.0
    """Used in ``360`` mode only."""
    lateral_m: float = 10.0
    density_threshold: int = 4
    """Minimum non-ground points per obstacle cell at ``density_reference_frames`` frames."""
    density_reference_frames: int = 6
    min_density: int = 2
    """Floor of the scaled density threshold (a single sparse frame)."""
    density_range_m: float = 25.0
    """> 0: beyond this range (cell centre from the cloud origin) the density threshold
    falls as ``(density_range_m / r) ** density_range_power`` (returns per cell fall with
    range: fewer rings and fewer points per ring cross an object), floored at
    ``min_density``; 0: one threshold everywhere (the method)."""
    density_range_power: float = 2.0
    """Exponent of the range scaling (2: a vertical surface's returns per cell fall as
    1/r in azimuth times 1/r in elevation)."""
    max_height_m: float = 4.0
    """An obstacle cell's maximum height above the road is below this: a cell whose
    points rise continuously past it (within ``tall_band_m`` below it and above it) is
    tall structure; points above it over a gap are overhead structure, ignored."""
    tall_band_m: float = 1.5
    max_width_m: float = 3.0
    max_length_m: float = 12.0
    min_cells: int = 2
    gap_fill_cells: int = 1
    """Unobserved cells (no point) within this many cells of an obstacle cell connect
    obstacle cells into one object (ring gaps on a roof, occlusion); 0 disables."""
    gap_fill_lateral: bool = False
    """Unobserved cells bridge sideways (y) too; False: only along x (the gaps between a
    scanner's rings on one object, and its shadow, lie along the range, mostly x ahead: a
    pedestrian's shadow on a wall beside him no longer joins the two)."""
    gap_fill_weak: bool = True
    """Cells with non-ground points below the density threshold bridge like unobserved
    cells (a sparse ring along a car's side leaves obstacle cells and thinner cells
    between them); False: only unobserved cells bridge."""
    gap_fill_shadow_deg: float = 0.5
    """> 0: an unobserved cell bridges only in the shadow of an obstacle cell (one nearer to
    the sensor covers its bearing, in bins of this many degrees): occlusion, ring gaps
    behind an object's near face; a cell no beam reached over free road (a low forward
    scanner sees no road near the vehicle) does not; 0: every unobserved cell bridges."""
    split_oversize: bool = True
    """A component joined through unobserved cells (``gap_fill_cells``) that no box within
    the size limits can hold is split into its obstacle cells' own components (a row of
    parked cars is several objects); False: dropped whole."""
    split_length_m: float = 7.0
    """With ``split_oversize``: a bridged component whose axis-aligned extent exceeds this
    (longer than a car) is split as well; 0: only those no box within the limits holds."""
    box_angle_steps: int = 18
    """Orientations tried (over 90 degrees) for the minimum-area box."""
    recent_frames: int = 3
    """> 0: a cell is also dense when the points of the newest ``recent_frames`` fused
    frames reach the threshold for that many frames (moving objects smear over the
    fused window); 0: the method as published (all fused points, one threshold)."""
    min_newest_points: int = 1
    """> 0: an object needs this many points of the newest fused frame (age 0): no ghosts
    at the old positions of a moving object; 0: off (the method)."""
    box_max_age: int = 0
    """>= 0: report each object's box from its points of fused frames up to this age (the
    newest positions of a moving object), when it has ``box_min_points`` of them; -1:
    from all fused points (the method)."""
    box_min_points: int = 3
    ground_roi_margin_m: float = 2.0
    """>= 0: the ground is classified only within the grid's extent plus this margin
    (``points/ground`` then covers that region; the sensor height still comes from the
    whole cloud); < 0: the whole cloud (slower: a spinning sensor's points behind and
    beside the grid)."""
    age_field: str = "age"
    """Point field telling the source frame of each fused point (number of frames)."""
    ring_fields: list[str] = field(default_factory=lambda: ["ring", "layer"])
    """Point fields tried (in order) for the scan line of each point (the ground's
    occluder test, ``ground.occluder_height_m``)."""
    reflectance_field: str = "intensity"
    reflectance_scale: float = 1.0
    """Divide the reflectance field by this to get [0, 1] (e.g. 255 for uint8)."""
    base_height_m: float = -1.0
    """Height of ``base_link`` above the road; >= 0: the node takes the ground prior as this
    plus the z of the cloud frame in ``base_link`` (TF); < 0: ``ground.sensor_height_m``."""
    fixed_frames: list[str] = field(default_factory=lambda: ["map", "odom"])
    """Frames tried (in order) via TF for tracking in a fixed frame."""
    ground: GroundConfig = field(default_factory=GroundConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("cell_length_m", "cell_width_m", "range_ahead_m", "lateral_m",
                     "max_height_m", "max_width_m", "max_length_m", "reflectance_scale"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0")
        if self.range_behind_m < 0.0:
            raise ValueError("range_behind_m must be >= 0")
        if self.density_threshold < 1 or self.min_density < 1:
            raise ValueError("density_threshold and min_density must be >= 1")
        if self.gap_fill_cells < 0 or self.split_length_m < 0.0:
            raise ValueError("gap_fill_cells and split_length_m must be >= 0")
        if self.density_range_m < 0.0 or self.density_range_power < 0.0:
            raise ValueError("density_range_m and density_range_power must be >= 0")
        if self.density_reference_frames < 1 or self.min_cells < 1:
            raise ValueError("density_reference_frames and min_cells must be >= 1")
        if self.box_angle_steps < 1:
            raise ValueError("box_angle_steps must be >= 1")

    @property
    def x_min_m(self) -> float:
        """Rear edge of the grid."""
        return -self.range_behind_m if self.mode == "360" else 0.0

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(cells along x, cells along y)."""
        nx = int(math.ceil((self.range_ahead_m - self.x_min_m) / self.cell_length_m - 1e-9))
        ny = int(math.ceil(2.0 * self.lateral_m / self.cell_width_m - 1e-9))
        return nx, ny


def density_threshold_for(config: ObstacleDetectionConfig, n_frames: int) -> int:
    """The density threshold for a cloud fused from ``n_frames`` frames.

    ``ceil(density_threshold * n_frames / density_reference_frames)``, at least
    ``min_density`` (4 points with the paper's six frames).
    """
    n = max(int(n_frames), 1)
    thr = math.ceil(config.density_threshold * n / config.density_reference_frames - 1e-9)
    return max(int(thr), config.min_density)


def _cell_thresholds(config: ObstacleDetectionConfig, thr: int) -> np.ndarray | int:
    """Per-cell density threshold (nx * ny,) for ``density_range_m`` > 0, else ``thr``:
    ``max(min_density, ceil(thr * min(1, (density_range_m / r) ** power)))`` with ``r``
    the range of the cell centre."""
    if config.density_range_m <= 0.0 or thr <= config.min_density:
        return thr
    return _range_thresholds(config.x_min_m, config.cell_length_m, config.lateral_m,
                             config.cell_width_m, config.grid_shape, config.density_range_m,
                             config.density_range_power, thr, config.min_density)


@functools.lru_cache(maxsize=16)
def _range_thresholds(x_min, cell_l, lateral, cell_w, shape, r0, power, thr, floor
                      ) -> np.ndarray:
    nx, ny = shape
    xc = x_min + (np.arange(nx) + 0.5) * cell_l
    yc = -lateral + (np.arange(ny) + 0.5) * cell_w
    r = np.hypot(xc[:, None], yc[None, :]).reshape(-1)
    scale = np.minimum(1.0, (r0 / np.maximum(r, 1e-6)) ** power)
    out = np.maximum(np.ceil(thr * scale - 1e-9), floor).astype(np.int64)
    out.setflags(write=False)
    return out


@dataclass
class Detection:
    """Result of :func:`detect_obstacles` (all in the cloud's frame).

    ``centers`` (K, 3) box centres, ``sizes`` (K, 3) length (along ``yaw``), width,
    height; ``yaws`` (K,); ``n_points``, ``n_cells`` (K,); ``point_cluster`` (N,)
    int32 object index of every input point (``-1``: ground, unclustered or invalid);
    ``grid`` (nx, ny) int8 labels; ``ground`` the :class:`GroundResult`;
    ``density_threshold`` used; ``n_rejected`` components filtered out.
    """

    centers: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    n_points: np.ndarray
    n_cells: np.ndarray
    point_cluster: np.ndarray
    grid: np.ndarray
    ground: GroundResult
    density_threshold: int
    n_rejected: int = 0

    @property
    def n_objects(self) -> int:
        """Number of reported objects."""
        return int(self.centers.shape[0])


def detect_obstacles(
    points: np.ndarray, config: ObstacleDetectionConfig, n_frames: int = 1,
    reflectance: np.ndarray | None = None, sensor_height_m: float | None = None,
    point_age: np.ndarray | None = None, point_ring: np.ndarray | None = None,
) -> Detection:
    """Run steps 3-6 on ``points`` (N, 3) in a vehicle frame (x forward, z up).

    ``n_frames``: how many frames were fused into the cloud (scales the density
    threshold). ``sensor_height_m``: prior height of the frame origin above the road
    (default ``config.ground.sensor_height_m``). ``point_age`` (N,): source frame of
    each fused point (0 newest), used by ``box_max_age``; ``point_ring`` (N,): the scan
    line of each point (the ground's occluder test). Non-finite points are ignored.
    The work is done in the points' precision (single precision clouds: faster).
    """
    pts = _column_major(_as_points(points))
    n = pts.shape[0]
    valid = finite_rows(pts)
    keep = valid
    if config.ground_roi_margin_m >= 0.0:
        # the road profile is chained outward from the vehicle: points beyond the grid
        # (plus a margin) change nothing inside it; only these are classified, and all
        # the grid's work is on them (the grid lies inside)
        m = config.ground_roi_margin_m
        with np.errstate(invalid="ignore"):
            keep = (valid & (pts[:, 0] >= config.x_min_m - m)
                    & (pts[:, 0] <= config.range_ahead_m + m)
                    & (np.abs(pts[:, 1]) <= config.lateral_m + m))
    sub = None if keep.all() else np.flatnonzero(keep)
    x, y, z = _columns(pts, sub)
    ground_sub = classify_subset(pts, valid, sub, config.ground, reflectance=reflectance,
                                 sensor_height_m=sensor_height_m, ring=point_ring,
                                 frame_index=point_age, columns=(x, y, z),
                                 sub_mask=None if sub is None else keep)
    is_ground, hgt = ground_sub.is_ground, ground_sub.height_m
    ground = _full_ground(ground_sub, n, sub, valid, keep)
    age = None
    if point_age is not None:
        age = np.asarray(point_age).reshape(-1)
        age = age if sub is None else age[sub]
    thr = density_threshold_for(config, n_frames)
    nx, ny = config.grid_shape
    grid = np.full((nx, ny), GRID_UNKNOWN, dtype=np.int8)
    point_cluster = np.full(n, -1, dtype=np.int32)
    empty = _empty(n, grid, ground, thr, point_cluster)

    # every classified point inside the grid marks its cell as seen (truncation is floor
    # for the non-negative cell coordinates)
    ft = x.dtype.type
    fx = x - ft(config.x_min_m)    # (in place: the same single precision steps)
    fx /= ft(config.cell_length_m)
    fy = y + ft(config.lateral_m)
    fy /= ft(config.cell_width_m)
    inside = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny)
    if not inside.any():
        return empty
    # the cell of every classified point, nx * ny (one cell past the grid) outside it: no
    # gathers of the grid's points (the region of interest is about the grid)
    n_cells = nx * ny
    with np.errstate(invalid="ignore"):
        # (int32: a cheaper conversion; cells of points far outside may wrap, they are
        # outside and replaced)
        flat = fx.astype(np.int32)
        flat *= ny
        flat += fy.astype(np.int32)
    flat[~inside] = n_cells
    seen = np.bincount(flat, minlength=n_cells + 1)[:n_cells] > 0
    grid.reshape(-1)[seen] = GRID_FREE

    # A cell whose structure rises continuously past max_height_m (a wall, a pole, a
    # tree) is no obstacle cell. Points at or above max_height_m over a gap (a tunnel
    # ceiling or a canopy over a car) are overhead structure: they are ignored.
    ng = ~is_ground
    with np.errstate(invalid="ignore"):
        low = ng & (hgt < config.max_height_m)
        top = np.bincount(flat[ng & (hgt >= config.max_height_m)],
                          minlength=n_cells + 1)[:n_cells] > 0
        upper = np.bincount(flat[low & (hgt >= config.max_height_m - config.tall_band_m)],
                            minlength=n_cells + 1)[:n_cells] > 0
    low &= inside
    ci = np.flatnonzero(low)     # non-ground points below max_height_m in the grid
    flat_ci = flat[ci]
    count = np.bincount(flat_ci, minlength=n_cells)
    dense = count >= _cell_thresholds(config, thr)
    age_ci = None if age is None else age[ci]
    if config.recent_frames > 0 and age_ci is not None and n_frames > config.recent_frames:
        # a moving object smears over the fused frames: its cells of the newest frames
        # alone, at the threshold of that many frames, count as well
        recent = age_ci < config.recent_frames
        count_recent = np.bincount(flat_ci[recent], minlength=nx * ny)
        dense |= count_recent >= _cell_thresholds(
            config, density_threshold_for(config, config.recent_frames))
    obstacle = (dense & ~(top & upper)).reshape(nx, ny)
    eight = np.ones((3, 3), bool)
    connect = obstacle
    if config.gap_fill_cells > 0:
        # cells with no point at all next to obstacle cells (between the rings on a car
        # roof, occluded by the object) connect its parts; observed free cells do not
        # geodesic dilation: grow only through unobserved cells
        unknown = ~seen.reshape(nx, ny)
        if config.gap_fill_shadow_deg > 0.0:
            unknown &= _shadowed(obstacle, config)
        if config.gap_fill_weak:
            unknown = unknown | (count > 0).reshape(nx, ny)
        grow = eight if config.gap_fill_lateral else np.array([[0, 1, 0]] * 3, bool)
        connect = ndimage.binary_dilation(obstacle, grow, iterations=config.gap_fill_cells,
                                          mask=unknown | obstacle)
    labels, n_comp = ndimage.label(connect, structure=eight)
    labels[~obstacle] = 0
    if config.split_oversize and n_comp and connect is not obstacle:
        # a component too large for any box within the limits (or longer than
        # split_length_m), joined through unobserved cells (a row of parked cars bridged
        # across the gaps between them), falls back to its own obstacle cells'
        # components: several objects, or still a wall
        ext0 = _extents(labels, n_comp, config)
        big = ~_possible(ext0, config)
        if config.split_length_m > 0.0:
            # longer than one car: two parked cars bridged across the gap between them
            big |= ext0.max(axis=1) > config.split_length_m
        if big.any():
            raw, _n_raw = ndimage.label(obstacle, structure=eight)
            split = big[np.maximum(labels, 1) - 1] & (labels > 0)
            labels = np.where(split, raw + n_comp, labels)
            labels, n_comp = _compact_labels(labels)
    if n_comp == 0:
        return empty
    labels_flat = labels.reshape(-1)
    comp_of_pt = labels_flat[flat_ci] - 1  # -1: point not in an obstacle cell
    in_comp = comp_of_pt >= 0
    pidx = ci[in_comp]
    comp = comp_of_pt[in_comp]
    n_cells = np.bincount(labels_flat, minlength=n_comp + 1)[1:]
    age_p = None if age_ci is None else age_ci[in_comp]

    # components that no box within the size limits can hold (axis-aligned extent beyond
    # the limits' diagonal: façades, walls) are dropped before fitting boxes
    possible = _possible(_extents(labels, n_comp, config), config)
    fit = possible[comp]
    newest = None
    if config.box_max_age >= 0 and age_p is not None:
        # also the box of the newest frames (a moving object smears over the fused
        # frames); the size filter still judges the whole object
        newest = age_p[fit] <= config.box_max_age
    pf = pidx[fit]
    (centers, sizes, yaws), new_boxes = _oriented_boxes(
        x[pf], y[pf], z[pf], hgt[pf], comp[fit], n_comp, config.box_angle_steps, newest)
    sizes[~possible] = np.inf
    n_pts = np.bincount(comp, minlength=n_comp)
    out_c, out_s, out_y = centers, sizes, yaws
    if new_boxes is not None:
        c2, s2, y2, n_new = new_boxes
        use = (n_new >= config.box_min_points)[:, None]
        out_c = np.where(use, c2, centers)
        out_s = np.where(use, s2, sizes)
        out_y = np.where(use[:, 0], y2, yaws)
    keep = ((sizes[:, 1] <= config.max_width_m) & (sizes[:, 0] <= config.max_length_m)
            & (n_cells >= config.min_cells))
    if config.min_newest_points > 0 and age_p is not None and n_frames > 1:
        # an object without points in the newest frame is a ghost: where a moving object
        # was (its old positions in the fused window), or what is no longer seen
        keep &= np.bincount(comp[age_p == 0], minlength=n_comp) >= config.min_newest_points
    new_id = np.full(n_comp, -1, dtype=np.int32)
    new_id[keep] = np.arange(np.count_nonzero(keep), dtype=np.int32)
    point_cluster[pidx if sub is None else sub[pidx]] = new_id[comp]
    cell_comp = labels_flat - 1
    is_obj = cell_comp >= 0
    gflat = grid.reshape(-1)
    gflat[is_obj] = np.where(keep[cell_comp[is_obj]], GRID_OBJECT, GRID_REJECTED)
    return Detection(
        centers=out_c[keep], sizes=out_s[keep], yaws=out_y[keep], n_points=n_pts[keep],
        n_cells=n_cells[keep], point_cluster=point_cluster, grid=grid, ground=ground,
        density_threshold=thr, n_rejected=int(n_comp - np.count_nonzero(keep)),
    )


def _full_ground(res: GroundResult, n: int, sub: np.ndarray | None, valid: np.ndarray,
                 keep: np.ndarray | None = None) -> GroundResult:
    """The ground result of the classified points ``sub`` (None: all) over all ``n``
    points (the others: not ground, NaN height); ``keep``: the (N,) mask of ``sub`` when
    known (a masked assignment is cheaper than an indexed one)."""
    if sub is None:
        return GroundResult(res.is_ground, res.height_m, valid, res.sensor_height_m,
                            res.method, res.profile)
    is_ground = np.zeros(n, dtype=bool)
    height = np.full(n, np.nan, dtype=res.height_m.dtype)
    at = sub if keep is None else keep
    is_ground[at] = res.is_ground
    height[at] = res.height_m
    profile = dict(res.profile, n_classified=int(sub.size))
    return GroundResult(is_ground, height, valid, res.sensor_height_m, res.method, profile)


def _extents(labels, n_comp, config) -> np.ndarray:
    """(n_comp, 2) axis-aligned extents (x, y) in metres of labelled components."""
    slices = ndimage.find_objects(labels, max_label=n_comp)
    return np.array([[(sl[0].stop - sl[0].start) * config.cell_length_m,
                      (sl[1].stop - sl[1].start) * config.cell_width_m] if sl is not None
                     else [0.0, 0.0] for sl in slices]).reshape(-1, 2)


def _shadowed(obstacle: np.ndarray, config: ObstacleDetectionConfig) -> np.ndarray:
    """(nx, ny) cells whose centre lies behind an obstacle cell as seen from the origin:
    per bearing bin (``gap_fill_shadow_deg``) the nearest obstacle cell's range, from the
    bearing span of its corners."""
    nx, ny = obstacle.shape
    step = math.radians(config.gap_fill_shadow_deg)
    n_bins = int(math.ceil(2.0 * math.pi / step)) + 1
    c_amin, c_amax, c_rng = _cell_corners(config.x_min_m, config.cell_length_m,
                                          config.lateral_m, config.cell_width_m, (nx, ny))
    cells = np.flatnonzero(obstacle.reshape(-1))
    amin, amax = c_amin[cells], c_amax[cells]
    ok = (amax - amin) < 0.5 * np.pi          # a cell around the origin (360 mode): skip
    rng = c_rng[cells][ok]
    b0 = ((amin[ok] + np.pi) / step).astype(np.int64)
    nb = ((amax[ok] + np.pi) / step).astype(np.int64) - b0 + 1
    first = np.repeat(np.cumsum(nb) - nb, nb)
    bins = np.repeat(b0, nb) + np.arange(int(nb.sum())) - first
    nearest = np.full(n_bins, np.inf)
    np.minimum.at(nearest, bins, np.repeat(rng, nb))
    bc, rc = _cell_polar(config.x_min_m, config.cell_length_m, config.lateral_m,
                         config.cell_width_m, (nx, ny), step)
    return rc > nearest[bc]


@functools.lru_cache(maxsize=16)
def _cell_corners(x_min, cell_l, lateral, cell_w, shape
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per cell of a grid (flat, row-major): the smallest and largest bearing of its four
    corners and the range of its nearest corner (constant per geometry)."""
    nx, ny = shape
    ix, iy = np.divmod(np.arange(nx * ny), ny)
    x0 = x_min + ix * cell_l
    y0 = -lateral + iy * cell_w
    cx = x0[:, None] + np.array([0.0, 1.0, 0.0, 1.0]) * cell_l
    cy = y0[:, None] + np.array([0.0, 0.0, 1.0, 1.0]) * cell_w
    ang = np.arctan2(cy, cx)
    out = (ang.min(axis=1), ang.max(axis=1), np.hypot(cx, cy).min(axis=1))
    for a in out:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _cell_polar(x_min, cell_l, lateral, cell_w, shape, step) -> tuple[np.ndarray, np.ndarray]:
    """Bearing bin and range of every cell centre of a grid (constant per geometry)."""
    nx, ny = shape
    xc = x_min + (np.arange(nx) + 0.5) * cell_l
    yc = -lateral + (np.arange(ny) + 0.5) * cell_w
    bc = ((np.arctan2(yc[None, :], xc[:, None]) + np.pi) / step).astype(np.int64)
    rc = np.hypot(xc[:, None], yc[None, :])
    bc.setflags(write=False)
    rc.setflags(write=False)
    return bc, rc


def _possible(ext, config) -> np.ndarray:
    """Components whose extent a box within the size limits could hold (façades and long
    walls reach beyond the limits' diagonal)."""
    diag = math.hypot(config.max_length_m, config.max_width_m)
    return np.all(ext <= diag + max(config.cell_length_m, config.cell_width_m), axis=1)


def _compact_labels(labels) -> tuple[np.ndarray, int]:
    """Renumber the labels in use to 1..K (0 stays background)."""
    used = np.bincount(labels.reshape(-1)) > 0
    used[0] = False
    new = np.cumsum(used).astype(labels.dtype)   # label -> its rank among those in use
    new[0] = 0
    return new[labels], int(np.count_nonzero(used))


def _empty(n, grid, ground, thr, point_cluster) -> Detection:
    return Detection(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64),
                     np.zeros(0, np.int64), point_cluster, grid, ground, thr)


def _oriented_boxes(x, y, z, height, comp, n_comp, n_angles, newest=None):
    """Minimum-area oriented rectangles per component, with height above the road.

    Every component's points are rotated by ``n_angles`` orientations in [0, 90°);
    per component and orientation the extents come from one sort by component and
    ``minimum/maximum.reduceat``: no per-object Python loop over points. Returns
    ``(centers (K, 3), sizes (K, 3) = (length, width, height), yaws (K,))`` with the
    length along ``yaw`` in (-90°, 90°], and, when ``newest`` (bool per point) is given,
    the same boxes of each component's ``newest`` points plus their count
    ``(centers, sizes, yaws, n_newest)`` (else None), from the same rotated points (the
    sort puts each component's newest points first: their extents are a sub-range).
    """
    centers = np.zeros((n_comp, 3))
    sizes = np.zeros((n_comp, 3))
    yaws = np.zeros(n_comp)
    if comp.size == 0:
        return (centers, sizes, yaws), None
    if newest is not None and not newest.any():
        newest = None
    key = comp.astype(np.int64) if newest is None else 2 * comp.astype(np.int64) + ~newest
    if int(key.max()) < 32767:
        key = key.astype(np.int16)        # a radix sort
    order = np.argsort(key, kind="stable")
    k = key[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    ang = np.arange(n_angles) * (0.5 * np.pi / n_angles)
    ca, sa = np.cos(ang), np.sin(ang)
    # rows 0..A-1: along the axis at angle a (u); rows A..2A-1: across (v); one product
    # (numpy's own loops: a BLAS product may start threads, which a loaded machine
    # punishes; a broadcast (n, 1) * (A,) product is several times slower), reduced along
    # the points
    rot = np.concatenate([np.stack([ca, sa], axis=1), np.stack([-sa, ca], axis=1)])
    uv = np.einsum("ij,jk->ik", rot.astype(x.dtype), np.stack([x[order], y[order]]))
    lo = np.minimum.reduceat(uv, starts, axis=1).T      # (G, 2A)
    hi = np.maximum.reduceat(uv, starts, axis=1).T
    h = height[order]
    zo = z[order]
    ext = [lo[:, :n_angles], hi[:, :n_angles], lo[:, n_angles:], hi[:, n_angles:],
           np.maximum.reduceat(h, starts), np.minimum.reduceat(zo - h, starts),
           np.maximum.reduceat(zo, starts)]
    new_out = None
    if newest is None:
        ids = k[starts].astype(np.int64)
    else:
        # sub-groups (component, newest first): the component's extents combine them
        gk = k[starts].astype(np.int64)
        is_new = gk % 2 == 0
        if is_new.any():
            cn = gk[is_new] // 2
            c2 = np.zeros((n_comp, 3))
            s2 = np.zeros((n_comp, 3))
            y2 = np.zeros(n_comp)
            _fill_boxes(c2, s2, y2, cn, [e[is_new] for e in ext], ang)
            n_new = np.bincount(comp[newest], minlength=n_comp)
            new_out = (c2, s2, y2, n_new)
        ids_g = gk // 2
        first = np.flatnonzero(np.r_[True, ids_g[1:] != ids_g[:-1]])
        red = (np.minimum, np.maximum, np.minimum, np.maximum, np.maximum, np.minimum,
               np.maximum)
        ext = [f.reduceat(e, first, axis=0) for f, e in zip(red, ext)]
        ids = ids_g[first]
    _fill_boxes(centers, sizes, yaws, ids, ext, ang)
    return (centers, sizes, yaws), new_out


def _fill_boxes(centers, sizes, yaws, ids, ext, ang) -> None:
    """Write the minimum-area box of each group ``ids`` from its rotated extents ``ext``
    (umin, umax, vmin, vmax (G, A); hmax, base (lowest z - height), zmax (G,))."""
    umin, umax, vmin, vmax, hmax, base, zmax = ext
    du_all = (umax - umin).astype(np.float64)
    dv_all = (vmax - vmin).astype(np.float64)
    area = du_all * dv_all
    # prefer the perimeter-smaller box among equal areas (degenerate thin objects)
    area = area + 1e-6 * (du_all + dv_all)
    best = np.argmin(area, axis=1)
    rows = np.arange(ids.size)
    du = du_all[rows, best]
    dv = dv_all[rows, best]
    uc = 0.5 * (umax[rows, best].astype(np.float64) + umin[rows, best])
    vc = 0.5 * (vmax[rows, best].astype(np.float64) + vmin[rows, best])
    a = ang[best]
    cx = uc * np.cos(a) - vc * np.sin(a)
    cy = uc * np.sin(a) + vc * np.cos(a)
    long_u = du >= dv
    length = np.where(long_u, du, dv)
    width = np.where(long_u, dv, du)
    yaw = np.where(long_u, a, a + 0.5 * np.pi)
    yaw = np.where(yaw > 0.5 * np.pi, yaw - np.pi, yaw)
    hmax = hmax.astype(np.float64)
    base = np.minimum(base.astype(np.float64), zmax - hmax)   # road height under it
    centers[ids] = np.stack([cx, cy, base + 0.5 * hmax], axis=1)
    sizes[ids] = np.stack([length, width, hmax], axis=1)
    yaws[ids] = yaw
