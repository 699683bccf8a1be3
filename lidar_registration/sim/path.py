"""Street centerlines (curvature profiles integrated to a 2D path) and the terrain."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d


class Terrain:
    """Ground height h(x, y) in ENU: a gentle slope plus a long undulation."""

    def __init__(self, slope_e: float = 0.02, slope_n: float = 0.008, amp: float = 0.4,
                 wavelength: float = 160.0):
        self.slope_e, self.slope_n, self.amp = slope_e, slope_n, amp
        self.k = 2 * np.pi / wavelength

    def height(self, x, y):
        """Height (m) at ENU x, y."""
        return self.slope_e * x + self.slope_n * y + self.amp * np.sin(self.k * x)

    def gradient(self, x, y):
        """(dh/dx, dh/dy)."""
        x = np.asarray(x, dtype=float)
        return (self.slope_e + self.amp * self.k * np.cos(self.k * x),
                np.full_like(x, self.slope_n))


class FlatTerrain(Terrain):
    """h = 0 (indoor corridor)."""

    def __init__(self):
        super().__init__(0.0, 0.0, 0.0, 1.0)


class Centerline:
    """A smooth planar path sampled every ``ds`` metres of arc length.

    ``segments``: [(length_m, curvature_1_per_m), ...]; curvature changes are smoothed over
    ~10 m (clothoid-like transitions) so yaw rate and lateral acceleration stay continuous.
    """

    def __init__(self, segments, start_xy=(0.0, 0.0), start_heading=0.0, ds=0.25,
                 smooth_m=6.0):
        total = sum(length for length, _ in segments)
        n = int(np.ceil(total / ds)) + 1
        self.ds = ds
        self.s = np.arange(n) * ds
        kappa = np.zeros(n)
        s0 = 0.0
        for length, k in segments:
            kappa[(self.s >= s0) & (self.s < s0 + length)] = k
            s0 += length
        kappa[self.s >= s0] = segments[-1][1]
        self.kappa = gaussian_filter1d(kappa, smooth_m / ds, mode="nearest")
        self.heading = start_heading + np.concatenate(
            [[0.0], np.cumsum(0.5 * (self.kappa[1:] + self.kappa[:-1]) * ds)])
        c, sn = np.cos(self.heading), np.sin(self.heading)
        x = start_xy[0] + np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * ds)])
        y = start_xy[1] + np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * ds)])
        self.xy = np.column_stack([x, y])
        # C2 interpolation in s: the trajectory (and so the IMU) must not see the 0.25 m
        # sampling of the path as acceleration spikes.
        self._spline = CubicSpline(self.s, np.column_stack([x, y, self.heading, self.kappa]),
                                   axis=0)

    @property
    def length(self) -> float:
        """Arc length (m)."""
        return float(self.s[-1])

    def at(self, s):
        """(xy (N, 2), heading (N,), curvature (N,)) at arc lengths s (clamped)."""
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, self.s[-1])
        v = self._spline(s)
        return v[:, :2], v[:, 2], v[:, 3]

    def offset(self, s, lateral):
        """Points at arc length s and lateral offset (left positive) -> (N, 2)."""
        xy, psi, _ = self.at(s)
        lateral = np.broadcast_to(np.asarray(lateral, dtype=float), psi.shape)
        return xy + lateral[:, None] * np.column_stack([-np.sin(psi), np.cos(psi)])
