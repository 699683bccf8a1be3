"""Synthetic sweeps with exact ground truth for the deskew / fusion tests and benchmarks.

A vehicle moves with a constant body twist ``(v_base, w_base)`` so that
``T_world_base(t) = T0 exp(t xi)`` exactly; a spinning sensor (mounted by
``T_base_lidar``) sweeps a scene of static points. Each point is reported in
the sensor frame at its own time, together with its true coordinates in the
sensor frame at any requested time. IMU and odometry samples are generated
from the same twist.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import se3

__all__ = ["SyntheticDrive", "make_T_base_lidar", "make_scene"]


def make_T_base_lidar(lever_m=(0.6, -0.2, 1.2), rpy_deg=(0.5, -0.3, 2.0)) -> np.ndarray:
    """A non-trivial mounting ``T_base_lidar`` (lever arm + small boresight)."""
    return se3.make_T(Rotation.from_euler("xyz", rpy_deg, degrees=True), np.asarray(lever_m))


def make_scene(rng: np.random.Generator, n: int = 20000, extent_m: float = 40.0) -> np.ndarray:
    """Static world points on a box of walls plus ground and a few pillars: (n, 3)."""
    k = n // 6
    a = rng.uniform(-extent_m, extent_m, size=(6, k))
    h = rng.uniform(0.0, 8.0, size=(6, k))
    walls = [
        np.column_stack([a[0], np.full(k, extent_m * 0.4), h[0]]),
        np.column_stack([a[1], np.full(k, -extent_m * 0.35), h[1]]),
        np.column_stack([np.full(k, extent_m), a[2] * 0.4, h[2]]),
        np.column_stack([np.full(k, -extent_m), a[3] * 0.4, h[3]]),
        np.column_stack([a[4], a[5] * 0.4, np.zeros(k)]),
    ]
    ang = rng.uniform(0, 2 * np.pi, k)
    cx = rng.choice([-15.0, -5.0, 8.0, 20.0], k)
    cy = rng.choice([-6.0, 7.0], k)
    pillars = np.column_stack([cx + 0.5 * np.cos(ang), cy + 0.5 * np.sin(ang), h[5]])
    return np.vstack(walls + [pillars])


@dataclass
class SyntheticDrive:
    """Constant-twist drive: ``T_world_base(t) = T0 exp((t - t0) xi)``, xi = (v, w) in base."""

    v_base: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w_base: np.ndarray = field(default_factory=lambda: np.zeros(3))
    T_base_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    t0_ns: int = 1_700_000_000_000_000_000
    scan_period_s: float = 0.1

    def T_world_base(self, stamps_ns: np.ndarray) -> np.ndarray:
        dt = (np.asarray(stamps_ns, np.int64) - self.t0_ns) * 1e-9
        xi = np.concatenate([self.v_base, self.w_base])
        return se3.se3_exp(dt[..., None] * xi)

    def T_world_lidar(self, stamps_ns: np.ndarray) -> np.ndarray:
        return self.T_world_base(stamps_ns) @ self.T_base_lidar

    def sweep(self, world_points: np.ndarray, start_ns: int, rng: np.random.Generator,
              direction: str = "cw", start_azimuth_deg: float = 180.0,
              span_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(points_lidar, stamps_ns)``: each world point seen once, at the time the beam
        (rotating from ``start_azimuth_deg`` in ``direction``) passes its azimuth.

        The time of a point is found by fixed-point iteration so that its azimuth in
        the sensor frame at its own time is the beam azimuth at that time (near the
        sweep seam a point may wrap to the other end: harmless, the truth stays exact).
        """
        span = self.scan_period_s if span_s is None else span_s
        T0 = self.T_world_lidar(np.array([start_ns]))[0]
        p0 = se3.apply_T(se3.invert_T(T0), world_points)
        rng_m = np.linalg.norm(p0[:, :2], axis=1)
        keep = (rng_m > 1.0) & (rng_m < 80.0)
        p0 = p0[keep]
        world = world_points[keep]
        pts = p0
        for _ in range(4):  # fixed point: the beam azimuth in the frame at the point's time
            az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
            if direction == "cw":
                frac = np.mod(start_azimuth_deg - az, 360.0) / 360.0
            else:
                frac = np.mod(az - start_azimuth_deg, 360.0) / 360.0
            stamps = start_ns + np.round(frac * span * 1e9).astype(np.int64)
            T = self.T_world_lidar(stamps)
            pts = np.einsum("nji,nj->ni", T[:, :3, :3], world - T[:, :3, 3])
        return pts, stamps

    def truth_at(self, points_lidar: np.ndarray, stamps_ns: np.ndarray, target_ns: int
                 ) -> np.ndarray:
        """The measured points expressed in the sensor frame at ``target_ns``."""
        T = self.T_world_lidar(stamps_ns)
        world = np.einsum("nij,nj->ni", T[:, :3, :3], points_lidar) + T[:, :3, 3]
        Tt = self.T_world_lidar(np.array([target_ns]))[0]
        return se3.apply_T(se3.invert_T(Tt), world)

    def imu(self, start_ns: int, end_ns: int, rate_hz: float = 200.0
            ) -> tuple[np.ndarray, np.ndarray]:
        """Gyro samples ``(stamps_ns, w (n, 3))`` (constant body rate)."""
        step = int(1e9 / rate_hz)
        st = np.arange(start_ns - (start_ns % step), end_ns + step, step, dtype=np.int64)
        return st, np.tile(self.w_base, (len(st), 1))

    def odometry(self, start_ns: int, end_ns: int, rate_hz: float = 50.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(stamps_ns, T_odom_base (n, 4, 4), v_base (n, 3))`` (odom = world)."""
        step = int(1e9 / rate_hz)
        st = np.arange(start_ns - (start_ns % step), end_ns + step, step, dtype=np.int64)
        return st, self.T_world_base(st), np.tile(self.v_base, (len(st), 1))
