"""Scenario worlds: static triangle meshes with labels, planes, targets and traffic."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .mesh import (
    LABEL_GROUND,
    LABEL_OBJECT_BASE,
    LABEL_STATIC,
    MeshBuilder,
    box,
    box_template,
    car_template,
    cylinder,
    place,
    quad,
    ribbon,
    wall,
)
from .path import Centerline, FlatTerrain, Terrain


@dataclass
class MovingObject:
    """A box-like road user following the centerline at a lateral offset."""

    id: int
    cls: str
    size_lwh: tuple
    lateral: float
    s0: float          # arc length at t = 0
    speed: float       # along the centerline (negative: against it)
    reflectivity: float
    template: tuple    # (vertices, triangles) in the object frame, origin bottom centre

    def state(self, centerline, terrain, t):
        """(bottom-centre positions (N, 3), yaw (N,), velocity (N, 3)) at times t."""
        t = np.atleast_1d(np.asarray(t, dtype=float))

        def pos(tt):
            s = self.s0 + self.speed * tt
            xy = centerline.offset(s, self.lateral)
            return np.column_stack([xy, terrain.height(xy[:, 0], xy[:, 1])])

        p = pos(t)
        vel = (pos(t + 0.01) - pos(t - 0.01)) / 0.02
        _, psi, _ = centerline.at(self.s0 + self.speed * t)
        yaw = psi + (np.pi if self.speed < 0 else 0.0)
        return p, yaw, vel


@dataclass
class World:
    """Everything static about a scenario plus its road users."""

    scenario: str
    centerline: Centerline
    terrain: Terrain
    vertices: np.ndarray
    triangles: np.ndarray
    labels: np.ndarray
    reflectivity: np.ndarray
    sky_blocking: np.ndarray
    planes: list
    static_objects: list      # parked cars: dicts id, class, center_enu, size_lwh, yaw_rad
    targets: list             # signalised control targets
    start_station: float
    lane_offset: float
    cruise_mps: float
    slow_zones: list
    a_lat_max: float
    moving_objects: list = field(default_factory=list)
    stops: list = field(default_factory=list)     # [(station, None)]: calibration stops
    target_triangles: dict = field(default_factory=dict)  # target id -> triangle indices
    plane_triangles: dict = field(default_factory=dict)   # truth plane id -> triangle indices


#: Largest distance (m) of a surface's mesh vertices to its best-fit plane for the surface
#: to be listed as one planar surface; longer curved ones (terrain undulation, walls along
#: a curve) are cut into pieces along the road, each planar within this.
PLANAR_TOLERANCE_M = 0.05

#: Which listed surfaces a planar map should contain (``counted`` in the truth, the basis
#: of ``map.planes.true_count``), computed from the simulated returns on each surface: at
#: least ``min_returns`` returns over the drive, covering >= ``min_area_m2`` (occupied
#: ``cell_m`` cells in the surface's own coordinates) and >= ``min_width_m`` in both
#: in-plane principal directions of the hits (width ``sqrt(12 var)``, exact for a uniformly
#: covered rectangle).
PLANE_OBSERVATION_RULE = {"min_returns": 200, "min_area_m2": 5.0, "min_width_m": 1.5,
                          "cell_m": 0.5}


def _plane_record(pid, corners, kind="surface", max_dev_m=0.0):
    """Truth record of a rectangular planar surface; normal = (c1 - c0) x (c2 - c0)."""
    corners = np.asarray(corners, float)
    n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    n /= np.linalg.norm(n)
    return {"id": pid, "kind": kind, "normal": n.tolist(), "offset": float(n @ corners[0]),
            "corners_enu": corners.tolist(), "planar_max_dev_m": float(max_dev_m)}


def _fit_rectangle(points):
    """(corners (4, 3), max deviation) of the best-fit plane's bounding rectangle of points.

    Axes: the normal is the least-variance direction; u is horizontal for steep surfaces
    (walls: along the road), else the largest-variance direction; v = n x u.
    """
    mu = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mu, full_matrices=False)
    n = vt[2]
    if abs(n[2]) < 0.7:
        u = np.cross([0.0, 0.0, 1.0], n)
        u /= np.linalg.norm(u)
    else:
        u = vt[0]
    v = np.cross(n, u)
    rel = points - mu
    a, b = rel @ u, rel @ v
    c = mu + 0.5 * (a.min() + a.max()) * u + 0.5 * (b.min() + b.max()) * v
    hu, hv = 0.5 * (a.max() - a.min()) * u, 0.5 * (b.max() - b.min()) * v
    return np.array([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv]), \
        float(np.abs(rel @ n).max())


def _add_planar(mb, planes, plane_tris, vertices, triangles, label, refl, kind,
                sky_blocking=False, grid_cols=None):
    """Add a mesh piece and list it as planar surface(s) of ``kind``.

    ``grid_cols``: the piece is a ribbon / wall vertex grid (rows = stations, that many
    columns, triangles as :func:`mesh.grid_triangles`); it is cut greedily along the rows
    into pieces whose vertices lie within ``PLANAR_TOLERANCE_M`` of their plane. Without
    it the piece is one surface (a quad). Returns the triangle indices.
    """
    tri = mb.add(vertices, triangles, label, refl, sky_blocking=sky_blocking)
    if grid_cols is None:
        corners, dev = _fit_rectangle(np.asarray(vertices, float))
        pid = len(planes) + 1
        planes.append(_plane_record(pid, corners, kind, dev))
        plane_tris[pid] = tri
        return tri
    V = np.asarray(vertices, float).reshape(-1, grid_cols, 3)
    n_rows, q = len(V), grid_cols - 1
    half = (n_rows - 1) * q
    r0 = 0
    while r0 < n_rows - 1:
        # the last row r1 with rows r0..r1 planar: galloping, then bisection
        def fit(r, r0=r0):
            return _fit_rectangle(V[r0:r + 1].reshape(-1, 3))

        lo, step = r0 + 1, 1
        best = fit(lo)
        while lo + step < n_rows:
            trial = fit(lo + step)
            if trial[1] > PLANAR_TOLERANCE_M:
                break
            lo, best, step = lo + step, trial, 2 * step
        hi = min(lo + step, n_rows)            # first row known (or assumed) not to fit
        while hi - lo > 1:
            mid = (lo + hi) // 2
            trial = fit(mid)
            if trial[1] > PLANAR_TOLERANCE_M:
                hi = mid
            else:
                lo, best = mid, trial
        r1 = lo                                # rows r0..r1 (quads r0..r1-1)
        pid = len(planes) + 1
        planes.append(_plane_record(pid, best[0], kind, best[1]))
        quads = (np.arange(r0, r1)[:, None] * q + np.arange(q)).ravel()
        plane_tris[pid] = tri[np.concatenate([quads, half + quads])]
        r0 = r1
    return tri


def observe_planes(planes, plane_id, hit_enu, rule=None) -> None:
    """Add the observation of each truth surface by the drive, in place.

    ``plane_id`` (N,): the truth surface of each return (-1: none), ``hit_enu`` (N, 3) its
    noise-free hit point. Per surface: ``n_returns``, ``observed_area_m2`` (occupied
    ``cell_m`` cells in the surface's (u, v) coordinates), ``observed_extent_m`` (principal
    widths ``sqrt(12 var)`` of the hits, larger first) and ``counted``
    (``PLANE_OBSERVATION_RULE``).
    """
    rule = rule or PLANE_OBSERVATION_RULE
    plane_id = np.asarray(plane_id)
    hit_enu = np.asarray(hit_enu, float)
    sel = plane_id >= 0
    pid, hits = plane_id[sel], hit_enu[sel]
    order = np.argsort(pid, kind="stable")
    pid, hits = pid[order], hits[order]
    ids, start, counts = np.unique(pid, return_index=True, return_counts=True)
    where = {int(i): (int(a), int(c)) for i, a, c in zip(ids, start, counts)}
    for p in planes:
        a, c = where.get(int(p["id"]), (0, 0))
        corners = np.asarray(p["corners_enu"], float)
        e1, e2 = corners[1] - corners[0], corners[3] - corners[0]
        u = e1 / max(np.linalg.norm(e1), 1e-9)
        v = e2 / max(np.linalg.norm(e2), 1e-9)
        area, ext = 0.0, [0.0, 0.0]
        if c:
            rel = hits[a:a + c] - corners[0]
            uv = np.c_[rel @ u, rel @ v]
            cells = np.unique(np.floor(uv / rule["cell_m"]).astype(np.int64), axis=0)
            area = len(cells) * rule["cell_m"] ** 2
            # principal widths of the hits (a uniform strip of width w has variance w^2/12)
            lam = np.linalg.eigvalsh(np.cov(uv.T)) if c > 2 else np.zeros(2)
            ext = np.sqrt(12.0 * np.maximum(lam[::-1], 0.0)).tolist()
        p["n_returns"] = c
        p["observed_area_m2"] = float(area)
        p["observed_extent_m"] = [float(x) for x in ext]
        p["counted"] = bool(c >= rule["min_returns"] and area >= rule["min_area_m2"]
                            and min(ext) >= rule["min_width_m"])


def _segments_urban(total_needed):
    base = [(150.0, 0.0), (np.radians(70) * 45, 1 / 45.0), (90.0, 0.0),
            (np.pi / 2 * 14, -1 / 14.0), (110.0, 0.0), (np.radians(60) * 60, 1 / 60.0),
            (120.0, 0.0), (np.pi / 2 * 14, 1 / 14.0), (100.0, 0.0),
            (np.radians(80) * 40, -1 / 40.0)]
    return _truncate(base, total_needed)


def _truncate(base, total_needed):
    segs, total = [], 0.0
    while total < total_needed:
        for length, kappa in base:
            take = min(length, total_needed - total + 1.0)
            segs.append((take, kappa))
            total += take
            if total >= total_needed:
                break
    return segs


#: Stations (m from the urban start) of the optional calibration stops: after the first
#: curve, after the right-angle turn and after the third curve (four headings with the start).
URBAN_STOP_STATIONS = (190.0, 305.0, 475.0)


#: Extra plates of a calibration scene (station offset, lateral, height above the ground):
#: near and far, left and right, low and high, so that lever arm, boresight and the
#: trajectory decorrelate (Talaya et al.: ~15 signalised points per scene). Fourth value:
#: extra tilt (deg, up positive) of the plate beyond facing the sensor, so that plate normals
#: also point up and down (the normal-direction residual then constrains height, roll, pitch).
#: Fifth value: turn (deg, counter-clockwise seen from above) of the plate away from the
#: line of sight, so that normals also point left / right of it: a yaw error then moves the
#: returns along the normal and the point-to-plane equations see it (a plate facing the
#: sensor squarely does not). Tilt and turn together keep the incidence angle <= ~45 deg
#: (retro-reflective intensity above 180). The plates are CALIBRATION_PLATE_M square (more
#: returns per plate and a longer lever inside each plate than the 0.6 m control plates).
CALIBRATION_SCENE_TARGETS = ((-24.0, 7.9, 3.8, 30.0, 25.0), (-20.0, -8.3, 0.6, -30.0, -25.0),
                             (-12.0, 6.4, 0.5, 30.0, -30.0), (-6.0, -6.3, 4.0, -30.0, 30.0),
                             (0.5, 7.3, 2.0, 35.0, 25.0), (2.0, -8.0, 0.9, 30.0, -25.0),
                             (18.0, -6.5, 3.6, -30.0, 30.0), (21.0, 8.2, 0.7, 30.0, -30.0),
                             (26.0, -7.8, 2.4, -25.0, 25.0))
CALIBRATION_PLATE_M = 0.9


def build_world(scenario: str, route_length_m: float, seed: int, n_stops: int = 0) -> World:
    """The static world of a scenario, long enough for ``route_length_m`` of driving;
    ``n_stops`` (urban) adds that many calibration stops with signalised targets."""
    rng = np.random.default_rng([seed, 7])
    if scenario == "urban":
        return _build_urban(route_length_m, rng, n_stops)
    if scenario == "highway":
        return _build_highway(route_length_m, rng)
    if scenario == "corridor":
        return _build_corridor(rng)
    raise ValueError(f"unknown scenario {scenario!r}")


def _finish(scenario, mb, cl, terrain, planes, static_objects, targets, target_tris, **kw):
    v, f, lab, refl, sky = mb.build()
    return World(scenario=scenario, centerline=cl, terrain=terrain, vertices=v, triangles=f,
                 labels=lab, reflectivity=refl, sky_blocking=sky, planes=planes,
                 static_objects=static_objects, targets=targets, target_triangles=target_tris,
                 **kw)


def _add_target(mb, targets, target_tris, centerline, terrain, s, lateral, height, facing_lat):
    """A 0.6 m retro-reflective square plate facing the road, at (s, lateral, height)."""
    xy, psi, _ = centerline.at([s])
    p = centerline.offset([s], lateral)[0]
    z = terrain.height(p[0], p[1]) + height
    c = np.array([p[0], p[1], z])
    t = np.array([np.cos(psi[0]), np.sin(psi[0]), 0.0])          # along the road
    nrm = np.array([-np.sin(psi[0]), np.cos(psi[0]), 0.0]) * np.sign(facing_lat)
    up = np.array([0.0, 0.0, 1.0])
    h = 0.3
    corners = [c - h * t - h * up, c + h * t - h * up, c + h * t + h * up, c - h * t + h * up]
    corners = [q + 0.02 * nrm for q in corners]                 # just in front of its carrier
    tid = len(targets) + 1
    tri = mb.add(*quad(corners), LABEL_STATIC, 0.98)
    target_tris[tid] = tri
    targets.append({"id": tid, "center_enu": (c + 0.02 * nrm).tolist(), "normal_enu":
                    nrm.tolist(), "size_m": 0.6})


def _add_post_target(mb, targets, target_tris, centerline, terrain, s, lateral, height,
                     look_at_xy, look_at_z=None, tilt_deg=0.0, turn_deg=0.0, size_m=0.6):
    """A signalised target on a thin post: a ``size_m`` retro-reflective plate at ``height``,
    facing the point ``look_at_xy`` (horizontal normal), or the 3D point (``look_at_xy``,
    ``look_at_z``) when ``look_at_z`` is given (plate tilted towards the sensor), then
    tilted ``tilt_deg`` further up (normal elevation + tilt) and turned ``turn_deg`` about
    the vertical (normal azimuth + turn)."""
    p = centerline.offset([s], [lateral])[0]
    z0 = terrain.height(p[0], p[1]) + 0.15
    mb.add(*cylinder(0.04, height, [p[0], p[1], z0], resolution=8), LABEL_STATIC, 0.4)
    dz = 0.0 if look_at_z is None else look_at_z - (z0 + height)
    nrm = np.array([look_at_xy[0] - p[0], look_at_xy[1] - p[1], dz])
    nrm /= np.linalg.norm(nrm)
    side = np.array([-nrm[1], nrm[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    if look_at_z is not None:
        side /= np.linalg.norm(side)
        h_dir = np.array([nrm[0], nrm[1], 0.0]) / np.linalg.norm(nrm[:2])
        ct, st = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
        h_dir = np.array([ct * h_dir[0] - st * h_dir[1], st * h_dir[0] + ct * h_dir[1], 0.0])
        side = np.array([-h_dir[1], h_dir[0], 0.0])
        elev = np.arcsin(np.clip(nrm[2], -1.0, 1.0)) + np.radians(tilt_deg)
        nrm = np.cos(elev) * h_dir + np.array([0.0, 0.0, np.sin(elev)])
        up = np.cross(nrm, side)
    c = np.array([p[0], p[1], z0 + height]) + 0.06 * nrm
    h = 0.5 * size_m
    corners = [c - h * side - h * up, c + h * side - h * up, c + h * side + h * up,
               c - h * side + h * up]
    tid = len(targets) + 1
    target_tris[tid] = mb.add(*quad(corners), LABEL_STATIC, 0.98)
    targets.append({"id": tid, "center_enu": c.tolist(), "normal_enu": nrm.tolist(),
                    "size_m": float(size_m)})


def _buildings(mb, planes, plane_tris, rng, cl, terrain, s0, s1, side, setback, skip):
    """Buildings along one side between stations s0..s1, skipping [a, b] ranges; their
    façades, end and back walls are listed in ``planes`` (triangles in ``plane_tris``)."""
    s = s0
    while s < s1:
        length = rng.uniform(14, 40)
        a, b = s, min(s + length, s1)
        gap = rng.uniform(3, 9)
        s = b + gap
        if b - a < 6 or any(a < e1 and b > e0 for e0, e1 in skip):
            continue
        _, _, kap = cl.at(np.linspace(a, b, 20))
        sb = setback + rng.uniform(0, 1.5)
        depth = rng.uniform(8, 14)
        if np.max(np.abs(kap)) * (sb + depth) > 0.6 and np.sign(np.mean(kap)) == side:
            continue                                            # inner side of a sharp turn
        height = rng.uniform(8, 24)
        refl = rng.uniform(0.3, 0.7)
        front, back = side * sb, side * (sb + depth)
        _add_planar(mb, planes, plane_tris,
                    *wall(cl, terrain, a, b, front, -0.5, height, base_lateral=front),
                    LABEL_STATIC, refl, "facade", grid_cols=2)
        for e in (a, b):
            p0, p1 = cl.offset([e, e], [front, back])
            h0 = terrain.height(p0[0], p0[1])
            _add_planar(mb, planes, plane_tris,
                        *quad([[*p0, h0 - 0.5], [*p1, h0 - 0.5], [*p1, h0 + height],
                               [*p0, h0 + height]]), LABEL_STATIC, refl, "end_wall")
        _add_planar(mb, planes, plane_tris,
                    *wall(cl, terrain, a, b, back, -0.5, height, base_lateral=front),
                    LABEL_STATIC, refl, "back_wall", grid_cols=2)


def _build_urban(route_length_m, rng, n_stops=0):
    start = 25.0
    stops = [start + s for s in URBAN_STOP_STATIONS[:n_stops]]
    total = max(start + route_length_m, stops[-1] if stops else 0.0) + 80.0
    cl = Centerline(_segments_urban(total))
    terrain = Terrain()
    mb = MeshBuilder()
    planes, targets, target_tris, static_objects, plane_tris = [], [], {}, [], {}
    L = cl.length
    road, park, walk = 3.5, 5.5, 14.0
    tunnel = (start + 18.0, start + 44.0)
    # Ground: road (asphalt), curb faces, sidewalks / plazas.
    _add_planar(mb, planes, plane_tris,
                *ribbon(cl, terrain, 0, L, [-park, -road, 0.0, road, park], 0.0), LABEL_GROUND,
                0.12, "road", grid_cols=5)
    for side in (-1, 1):
        _add_planar(mb, planes, plane_tris, *wall(cl, terrain, 0, L, side * park, 0.0, 0.15),
                    LABEL_STATIC, 0.3, "curb", grid_cols=2)
        _add_planar(mb, planes, plane_tris,
                    *ribbon(cl, terrain, 0, L, [side * park, side * 9.0, side * walk], 0.15),
                    LABEL_GROUND, 0.25, "sidewalk", grid_cols=3)
    # Lane markings: dashed centre line, solid edge lines (5 mm proud of the asphalt).
    for s0 in np.arange(0, L - 3, 9.0):
        mb.add(*ribbon(cl, terrain, s0, s0 + 3.0, [-0.075, 0.075], 0.005, step=1.5),
               LABEL_GROUND, 0.85)
    for side in (-1, 1):
        lat = side * (road - 0.2)
        mb.add(*ribbon(cl, terrain, 0, L, [lat - 0.075, lat + 0.075], 0.005), LABEL_GROUND, 0.85)
    # Underpass: a slab over the road (blocks the sky), walls along it.
    a, b = tunnel
    _add_planar(mb, planes, plane_tris, *ribbon(cl, terrain, a, b, [-14.0, 14.0], 5.0),
                LABEL_STATIC, 0.35, "underpass_slab", sky_blocking=True, grid_cols=2)
    _add_planar(mb, planes, plane_tris, *ribbon(cl, terrain, a, b, [-14.0, 14.0], 6.2),
                LABEL_STATIC, 0.35, "underpass_top", sky_blocking=True, grid_cols=2)
    for e in (a, b):
        p0, p1 = cl.offset([e, e], [-14.0, 14.0])
        h0, h1 = terrain.height(p0[0], p0[1]), terrain.height(p1[0], p1[1])
        _add_planar(mb, planes, plane_tris,
                    *quad([[*p0, h0 + 5.0], [*p1, h1 + 5.0], [*p1, h1 + 6.2], [*p0, h0 + 6.2]]),
                    LABEL_STATIC, 0.35, "underpass_face", sky_blocking=True)
    for side in (-1, 1):
        _add_planar(mb, planes, plane_tris, *wall(cl, terrain, a, b, side * 8.0, -0.5, 5.0),
                    LABEL_STATIC, 0.35, "underpass_wall", grid_cols=2)
    # Buildings both sides.
    for side in (-1, 1):
        _buildings(mb, planes, plane_tris, rng, cl, terrain, 0.0, L, side, 9.0,
                   [(a - 3, b + 3)])
    # Poles (street lights) with signalised targets on some.
    for k, s in enumerate(np.arange(8.0, L, 24.0)):
        for side in (-1, 1):
            if a - 2 < s < b + 2:
                continue
            lat = side * 6.2
            p = cl.offset([s], [lat])[0]
            base = [p[0], p[1], terrain.height(p[0], p[1]) + 0.15]
            mb.add(*cylinder(0.09, 6.5, base), LABEL_STATIC, 0.5)
            if s < start + 40 and (k + (side > 0)) % 2 == 0:
                _add_target(mb, targets, target_tris, cl, terrain, s, lat - side * 0.1, 2.4,
                            -side)
    # Signalised control targets on posts around the start (seen from the stationary scans).
    for here in [start] + stops:
        look = cl.offset([here], [-1.75])[0]
        for ds, lat, hgt in [(-16, -6.6, 1.4), (-9, 7.0, 2.6), (-3, -7.4, 3.2), (5, 6.8, 1.2),
                             (9, -6.9, 2.2), (14, 7.6, 3.0)]:
            _add_post_target(mb, targets, target_tris, cl, terrain, here + ds, lat, hgt, look)
        if n_stops:
            # Calibration scene (only with --stops: the default world is unchanged): nine
            # more plates, 15 per scene, spread in range (6-26 m), azimuth and height
            # (0.5-4 m), tilted to face the sensor (~1.95 m above the road) in 3D, then
            # tilted and turned further (CALIBRATION_SCENE_TARGETS).
            z_look = terrain.height(look[0], look[1]) + 1.95
            for ds, lat, hgt, tilt, turn in CALIBRATION_SCENE_TARGETS:
                _add_post_target(mb, targets, target_tris, cl, terrain, here + ds, lat, hgt,
                                 look, z_look, tilt, turn, CALIBRATION_PLATE_M)
    # Parked cars in the parking strips (static objects).
    template = car_template()
    for side in (-1, 1):
        for s in np.arange(3.0, L - 5, 6.5):
            if rng.random() > 0.45 or (a - 8 < s < b + 5):
                continue
            _, _, kap = cl.at([s])
            if abs(kap[0]) > 0.02:
                continue
            oid = len(static_objects) + 1
            lat = side * 4.5
            p = cl.offset([s], [lat])[0]
            _, psi, _ = cl.at([s])
            pb = [p[0], p[1], terrain.height(p[0], p[1])]
            mb.add(*place(template, pb, psi[0]), LABEL_OBJECT_BASE + oid, 0.3)
            static_objects.append({"id": oid, "class": "car", "center_enu":
                                   [pb[0], pb[1], pb[2] + 0.75], "size_lwh": [4.5, 1.8, 1.5],
                                   "yaw_rad": float(psi[0])})
    return _finish("urban", mb, cl, terrain, planes, static_objects, targets, target_tris,
                   plane_triangles=plane_tris, start_station=start, lane_offset=-1.75,
                   cruise_mps=10.0,
                   slow_zones=[(start + 110, start + 125, 4.0)], a_lat_max=2.5,
                   stops=[(s, None) for s in stops])


def _build_highway(route_length_m, rng):
    start = 40.0
    total = start + route_length_m + 150.0
    segs = _truncate([(400.0, 0.0), (300.0, 1 / 600.0), (300.0, 0.0), (250.0, -1 / 450.0)],
                     total)
    cl = Centerline(segs, smooth_m=20.0)
    terrain = Terrain(slope_e=0.015, slope_n=0.0, amp=1.0, wavelength=400.0)
    mb = MeshBuilder()
    planes, targets, target_tris, static_objects, plane_tris = [], [], {}, [], {}
    L = cl.length
    edge = 12.5
    _add_planar(mb, planes, plane_tris,
                *ribbon(cl, terrain, 0, L, [-edge, -6.0, 0.0, 6.0, edge], 0.0, step=2.0),
                LABEL_GROUND, 0.12, "road", grid_cols=5)
    for side in (-1, 1):
        _add_planar(mb, planes, plane_tris,
                    *ribbon(cl, terrain, 0, L, [side * edge, side * 20.0, side * 30.0], 0.0,
                            step=2.0), LABEL_GROUND, 0.2, "verge", grid_cols=3)
        for lat in (0.5, 4.25, 8.0, 11.75):       # lane lines (dashed inner, solid edges)
            dashed = lat in (4.25, 8.0)
            step = 12.0 if dashed else None
            if dashed:
                for s0 in np.arange(0, L - 6, step):
                    mb.add(*ribbon(cl, terrain, s0, s0 + 6.0, [side * lat - 0.08,
                                                              side * lat + 0.08], 0.005,
                                   step=3.0), LABEL_GROUND, 0.85)
            else:
                mb.add(*ribbon(cl, terrain, 0, L, [side * lat - 0.1, side * lat + 0.1], 0.005,
                               step=2.0), LABEL_GROUND, 0.85)
        # Guard rail: a 0.3 m band at 0.6-0.9 m plus posts every 4 m.
        mb.add(*wall(cl, terrain, 0, L, side * (edge + 0.3), 0.6, 0.9, step=2.0), LABEL_STATIC,
               0.6)
        for s in np.arange(0, L, 4.0):
            p = cl.offset([s], [side * (edge + 0.4)])[0]
            mb.add(*box((0.1, 0.1, 0.9), [p[0], p[1], 0], 0.0,
                        z_bottom=terrain.height(p[0], p[1])), LABEL_STATIC, 0.5)
        for s in np.arange(20.0, L, 50.0):
            p = cl.offset([s], [side * (edge + 1.5)])[0]
            mb.add(*cylinder(0.12, 10.0, [p[0], p[1], terrain.height(p[0], p[1])]),
                   LABEL_STATIC, 0.5)
            if s < start + 60:
                _add_target(mb, targets, target_tris, cl, terrain, s, side * (edge + 1.35), 2.5,
                            -side)
    # Median barrier.
    mb.add(*wall(cl, terrain, 0, L, -0.3, 0.0, 0.9, step=2.0), LABEL_STATIC, 0.4)
    mb.add(*wall(cl, terrain, 0, L, 0.3, 0.0, 0.9, step=2.0), LABEL_STATIC, 0.4)
    # Overpass (short GNSS outage) every 600 m, first at start + 250.
    for s0 in np.arange(start + 250.0, L - 30, 600.0):
        mb.add(*ribbon(cl, terrain, s0, s0 + 14.0, [-30.0, 30.0], 6.0, step=2.0), LABEL_STATIC,
               0.35, sky_blocking=True)
        mb.add(*ribbon(cl, terrain, s0, s0 + 14.0, [-30.0, 30.0], 7.2, step=2.0), LABEL_STATIC,
               0.35, sky_blocking=True)
        for side in (-1, 1):
            mb.add(*wall(cl, terrain, s0 + 2, s0 + 12, side * 16.0, -0.5, 6.0, step=2.0),
                   LABEL_STATIC, 0.35)
    # Noise barrier walls (planar on the straights).
    for side in (-1, 1):
        _buildings(mb, planes, plane_tris, rng, cl, terrain, 0.0, L, side, 24.0, [])
    return _finish("highway", mb, cl, terrain, planes, static_objects, targets, target_tris,
                   plane_triangles=plane_tris, start_station=start, lane_offset=-6.125,
                   cruise_mps=20.0, slow_zones=[],
                   a_lat_max=2.0)


def _build_corridor(rng):
    """An L-shaped indoor corridor (exact planes): 6 m wide, 3 m high."""
    cl = Centerline([(38.0, 0.0), (np.pi / 2 * 3.0, 1 / 3.0), (60.0, 0.0)], start_xy=(-4.0, 0.0),
                    smooth_m=0.8)
    terrain = FlatTerrain()
    mb = MeshBuilder()
    planes, targets, target_tris, plane_tris = [], [], {}, {}
    H, x0, xa, xb, y0, y1, ya = 3.0, -15.0, 34.0, 40.0, -3.0, 70.0, 3.0
    # x0: west end wall, walls y=y0 (x0..xb), y=ya (x0..xa), x=xa (ya..y1), x=xb (y0..y1), y=y1.

    def surface(c, label, refl, kind):
        plane_tris[len(planes) + 1] = mb.add(*quad(c), label, refl)
        planes.append(_plane_record(len(planes) + 1, c, kind))

    def vwall(p, q, refl=0.55):
        surface([[p[0], p[1], 0.0], [q[0], q[1], 0.0], [q[0], q[1], H], [p[0], p[1], H]],
                LABEL_STATIC, refl, "wall")

    surface([[x0, y0, 0.0], [xb, y0, 0.0], [xb, y1, 0.0], [x0, y1, 0.0]], LABEL_GROUND, 0.3,
            "floor")
    surface([[x0, y0, H], [x0, y1, H], [xb, y1, H], [xb, y0, H]], LABEL_STATIC, 0.6, "ceiling")
    vwall((x0, y0), (xb, y0))
    vwall((xb, y0), (xb, y1))
    vwall((xb, y1), (xa, y1))
    vwall((xa, y1), (xa, ya))
    vwall((xa, ya), (x0, ya))
    vwall((x0, ya), (x0, y0))
    # Clutter: cabinets / boxes against the walls (non-planar class for EM).
    for k in range(8):
        x = rng.uniform(x0 + 4, xa - 2)
        side_y = y0 + 0.35 if k % 2 else ya - 0.35
        mb.add(*box((rng.uniform(0.6, 1.6), 0.6, rng.uniform(0.8, 2.0)), [x, side_y, 0], 0.0,
                    z_bottom=0.0), LABEL_STATIC, 0.4)
    for x, y in [(0.0, y0 + 0.01), (8.0, ya - 0.01), (16.0, y0 + 0.01)]:
        nrm = np.array([0.0, 1.0 if y < 0 else -1.0, 0.0])
        c = np.array([x, y, 1.5]) + 0.01 * nrm
        corners = [c + [-0.3, 0, -0.3], c + [0.3, 0, -0.3], c + [0.3, 0, 0.3], c + [-0.3, 0, 0.3]]
        tid = len(targets) + 1
        target_tris[tid] = mb.add(*quad(corners), LABEL_STATIC, 0.98)
        targets.append({"id": tid, "center_enu": c.tolist(), "normal_enu": nrm.tolist(),
                        "size_m": 0.6})
    return _finish("corridor", mb, cl, terrain, planes, [], targets, target_tris,
                   plane_triangles=plane_tris, start_station=2.0, lane_offset=0.0,
                   cruise_mps=1.8, slow_zones=[],
                   a_lat_max=1.0)


def add_traffic(world: World, t_s, s_ego, seed: int) -> None:
    """Moving cars / trucks / pedestrians placed to meet the ego vehicle during the drive."""
    rng = np.random.default_rng([seed, 11])
    duration = float(t_s[-1])
    objs = []
    next_id = len(world.static_objects) + 1

    def ego_s(t):
        return float(np.interp(t, t_s, s_ego)) + world.start_station

    car = car_template()
    if world.scenario == "urban":
        for tm in np.arange(1.5, duration, 3.5):       # oncoming cars meet the ego at tm
            v = rng.uniform(8.0, 12.0)
            objs.append(MovingObject(next_id, "car", (4.5, 1.8, 1.5), 1.75, ego_s(tm) + v * tm,
                                     -v, 0.3, car))
            next_id += 1
        objs.append(MovingObject(next_id, "car", (4.5, 1.8, 1.5), -1.75, world.start_station +
                                 22.0, 11.0, 0.3, car))
        next_id += 1
        ped = box_template(0.5, 0.6, 1.75)
        for tm in np.arange(0.5, duration, 2.0):
            side = rng.choice([-1.0, 1.0])
            v = rng.uniform(1.0, 1.6) * rng.choice([-1.0, 1.0])
            objs.append(MovingObject(next_id, "pedestrian", (0.5, 0.6, 1.75), side *
                                     rng.uniform(6.0, 7.0), ego_s(tm) + rng.uniform(5, 25) -
                                     v * tm, v, 0.3, ped))
            next_id += 1
    elif world.scenario == "highway":
        truck = box_template(12.0, 2.5, 3.8)
        for k in range(int(duration / 3) + 2):
            big = k % 3 == 0
            lane = -(0.5 + 1.875 + 3.75 * rng.choice([0, 2]))   # not the ego's lane
            v = rng.uniform(17.0, 26.0) if not big else rng.uniform(15.0, 19.0)
            s0 = world.start_station + rng.uniform(-80, 200)
            objs.append(MovingObject(next_id, "truck" if big else "car",
                                     (12.0, 2.5, 3.8) if big else (4.5, 1.8, 1.5), lane, s0, v,
                                     0.4 if big else 0.3, truck if big else car))
            next_id += 1
        for tm in np.arange(1.0, duration, 2.5):
            v = rng.uniform(20.0, 28.0)
            lane = 0.5 + 1.875 + 3.75 * rng.integers(0, 3)
            objs.append(MovingObject(next_id, "car", (4.5, 1.8, 1.5), lane, ego_s(tm) + v * tm,
                                     -v, 0.3, car))
            next_id += 1
    elif world.scenario == "corridor":
        ped = box_template(0.5, 0.6, 1.75)
        for k in range(2):
            v = -1.2 if k == 0 else 1.0
            objs.append(MovingObject(next_id, "pedestrian", (0.5, 0.6, 1.75), 1.8 * (1 - 2 * k),
                                     world.start_station + 12.0 + 10 * k, v, 0.3, ped))
            next_id += 1
    world.moving_objects = objs
