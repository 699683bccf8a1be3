"""Synthetic planar scenes and a VLP-16-like ray caster for the planar-map tests."""

import numpy as np


def rect(center, u, v, half_u, half_v):
    """A rectangle: dict with unit normal, offset, centre, axes and half extents."""
    center, u, v = (np.asarray(x, float) for x in (center, u, v))
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    n = np.cross(u, v)
    return {"normal": n, "offset": float(n @ center), "center": center, "u": u, "v": v,
            "half": np.array([half_u, half_v], float)}


def corridor(length=60.0, width=4.0, height=3.0):
    """Floor, ceiling, two side walls, two end walls."""
    L, W, H = length, width, height
    ex, ey, ez = np.eye(3)
    return [
        rect([L / 2, 0, 0], ex, ey, L / 2, W / 2),            # floor
        rect([L / 2, 0, H], ex, -ey, L / 2, W / 2),           # ceiling
        rect([L / 2, W / 2, H / 2], ex, ez, L / 2, H / 2),    # left wall
        rect([L / 2, -W / 2, H / 2], ex, -ez, L / 2, H / 2),  # right wall
        rect([0, 0, H / 2], ey, ez, W / 2, H / 2),            # start wall
        rect([L, 0, H / 2], ey, -ez, W / 2, H / 2),           # end wall
    ]


def urban(length=120.0, street=16.0, end_walls=False, depth=8.0):
    """Ground plus façades of separate buildings (with gaps) on both sides of a street;
    ``end_walls`` adds the buildings' side walls (normal along the street)."""
    ex, ey, ez = np.eye(3)
    out = [rect([length / 2, 0, 0], ex, ey, length / 2 + 10, street / 2 + 2)]
    x = 0.0
    rng = np.random.default_rng(0)
    for side in (1, -1):
        x = 2.0
        while x < length - 10:
            w = rng.uniform(12, 25)
            h = rng.uniform(6, 15)
            setback = rng.uniform(0, 1.5)
            y = side * (street / 2 + setback)
            out.append(rect([x + w / 2, y, h / 2], ex if side > 0 else -ex, ez, w / 2, h / 2))
            if end_walls:
                yc = y + side * depth / 2
                out.append(rect([x, yc, h / 2], ey if side > 0 else -ey, ez, depth / 2, h / 2))
                out.append(rect([x + w, yc, h / 2], -ey if side > 0 else ey, ez, depth / 2,
                                h / 2))
            x += w + rng.uniform(4, 8)
    return out


def cast(planes, origin, n_az=900, elev_deg=None, max_range=60.0, sigma=0.02, rng=None):
    """VLP-16-like scan from ``origin``: nearest rectangle hit per ray, range noise sigma."""
    rng = rng or np.random.default_rng()
    elev = np.deg2rad(np.linspace(-15, 15, 16) if elev_deg is None else elev_deg)
    az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
    E, A = np.meshgrid(elev, az, indexing="ij")
    d = np.c_[(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(),
              np.sin(E).ravel()]
    best = np.full(len(d), np.inf)
    for p in planes:
        den = d @ p["normal"]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (p["offset"] - origin @ p["normal"]) / den
            hit = origin + t[:, None] * d
        rel = hit - p["center"]
        inside = (np.abs(rel @ p["u"]) <= p["half"][0]) & (np.abs(rel @ p["v"]) <= p["half"][1])
        ok = inside & (t > 0.3) & (t < max_range) & np.isfinite(t)
        best = np.where(ok & (t < best), t, best)
    ok = np.isfinite(best)
    r = best[ok] + rng.normal(scale=sigma, size=ok.sum())
    return origin + r[:, None] * d[ok]


def drive(planes, start, end, step_m, z=1.5, **kw):
    """Scans along a straight line: list of (points, origin)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    n = int(np.linalg.norm(end - start) // step_m) + 1
    out = []
    for i in range(n):
        o = start + (end - start) * i / max(n - 1, 1)
        o = np.r_[o[:2], z]
        out.append((cast(planes, o, **kw), o))
    return out


def pole(x, y, height=6.0, half=0.1):
    """A thin vertical post (four 2*half-wide faces): a linear point group, no plane."""
    ex, ey, ez = np.eye(3)
    c = np.array([x, y, height / 2])
    return [rect(c + half * ex, ey, ez, half, height / 2),
            rect(c - half * ex, -ey, ez, half, height / 2),
            rect(c + half * ey, -ex, ez, half, height / 2),
            rect(c - half * ey, ex, ez, half, height / 2)]
