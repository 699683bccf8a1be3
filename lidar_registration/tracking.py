"""Multi-object tracking of detected obstacles: constant-velocity Kalman filters.

One ``filterpy.kalman.KalmanFilter`` per object, state ``[x, y, vx, vy]`` in a fixed
frame (``map`` / ``odom`` when the ego pose is known; otherwise the vehicle frame,
where the velocities are relative to the moving vehicle). Per frame:

1. predict every track to the frame time (white-acceleration process noise
   ``accel_noise_mps2``);
2. associate: squared Mahalanobis distance of every detection centre to every
   predicted track, gated by ``gate_chi2`` (2 degrees of freedom) and by
   ``gate_distance_m``; optimal assignment with ``scipy.optimize.linear_sum_assignment``;
3. update matched tracks; unmatched detections start tentative tracks (birth);
   a tentative track is confirmed after ``min_hits`` consecutive hits; a track is
   deleted after ``max_misses`` frames without a match (a tentative track at its
   first miss) or when it has not been seen for ``max_coast_s`` (death).

Ids are stable integers, never reused within a tracker. A time step backwards or
larger than ``max_dt_s`` resets the tracker (reported through :attr:`Tracker.resets`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

__all__ = ["Track", "Tracker", "TrackingConfig"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackingConfig:
    """Parameters of the tracker (ROS parameters ``tracking.*``)."""

    enabled: bool = True
    measurement_noise_m: float = 0.3
    accel_noise_mps2: float = 3.0
    initial_velocity_std_mps: float = 8.0
    gate_chi2: float = 13.8
    """Squared Mahalanobis gate (2 dof; 13.8 ~ 99.9 %)."""
    gate_distance_m: float = 4.0
    min_hits: int = 3
    max_misses: int = 3
    max_coast_s: float = 1.0
    max_dt_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("measurement_noise_m", "accel_noise_mps2", "initial_velocity_std_mps",
                     "gate_chi2", "gate_distance_m", "max_coast_s", "max_dt_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"tracking.{name} must be > 0")
        if self.min_hits < 1 or self.max_misses < 0:
            raise ValueError("tracking.min_hits must be >= 1 and max_misses >= 0")


@dataclass
class Track:
    """One tracked object. ``kf.x`` is ``[x, y, vx, vy]`` in the tracker's frame."""

    id: int
    kf: KalmanFilter
    size: np.ndarray
    yaw: float
    z: float
    hits: int = 1
    misses: int = 0
    age: int = 1
    confirmed: bool = False
    last_stamp_ns: int = 0
    first_stamp_ns: int = 0
    history: list = field(default_factory=list)

    @property
    def position(self) -> np.ndarray:
        """(x, y) estimate."""
        return self.kf.x[:2, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        """(vx, vy) estimate, m/s."""
        return self.kf.x[2:, 0].copy()

    @property
    def speed(self) -> float:
        """Speed estimate, m/s."""
        return float(np.hypot(*self.velocity))


class Tracker:
    """Constant-velocity Kalman multi-object tracker (see module doc)."""

    def __init__(self, config: TrackingConfig | None = None) -> None:
        self.config = config or TrackingConfig()
        self.tracks: list[Track] = []
        self.next_id = 1
        self.last_stamp_ns: int | None = None
        self.resets = 0
        self.deleted_ids: list[int] = []

    def reset(self) -> None:
        """Drop every track (ids keep counting up)."""
        self.deleted_ids.extend(t.id for t in self.tracks)
        self.tracks = []
        self.last_stamp_ns = None

    def _new_filter(self, xy: np.ndarray) -> KalmanFilter:
        cfg = self.config
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([[xy[0]], [xy[1]], [0.0], [0.0]])
        kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        kf.R = np.eye(2) * cfg.measurement_noise_m ** 2
        kf.P = np.diag([cfg.measurement_noise_m ** 2] * 2
                       + [cfg.initial_velocity_std_mps ** 2] * 2)
        return kf

    def _predict(self, dt: float) -> None:
        F = np.array([[1.0, 0, dt, 0], [0, 1.0, 0, dt], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
        Q = Q_discrete_white_noise(dim=2, dt=dt, var=self.config.accel_noise_mps2 ** 2,
                                   block_size=2, order_by_dim=False)
        for t in self.tracks:
            t.kf.predict(F=F, Q=Q)

    def update(self, stamp_ns: int, centers: np.ndarray, sizes: np.ndarray | None = None,
               yaws: np.ndarray | None = None) -> np.ndarray:
        """Advance to ``stamp_ns`` with detections ``centers`` (K, 2 or 3) in the frame.

        Returns ``det_track`` (K,) int: the track id each detection was assigned to
        (new tracks included). ``self.tracks`` holds the surviving tracks afterwards,
        ``self.deleted_ids`` collects ids that died (the caller may clear it).
        """
        cfg = self.config
        centers = np.asarray(centers, dtype=float)
        centers = np.zeros((0, 3)) if centers.size == 0 else np.atleast_2d(centers)
        k = centers.shape[0]
        sizes = np.zeros((k, 3)) if sizes is None else np.asarray(sizes, dtype=float)
        yaws = np.zeros(k) if yaws is None else np.asarray(yaws, dtype=float)
        stamp_ns = int(stamp_ns)
        if self.last_stamp_ns is not None:
            dt = (stamp_ns - self.last_stamp_ns) * 1e-9
            if dt < 0.0 or dt > cfg.max_dt_s:
                _LOG.warning("tracker reset: time step %.3f s", dt)
                self.resets += 1
                self.reset()
            elif dt > 0.0:
                self._predict(dt)
        self.last_stamp_ns = stamp_ns
        det_track = np.full(k, -1, dtype=np.int64)
        xy = centers[:, :2]
        matched_tracks: set[int] = set()
        if self.tracks and k:
            # all tracks at once: innovation covariance S = H P H^T + R (H picks x, y),
            # squared Mahalanobis distance of every detection to every track
            pos = np.array([t.kf.x[:2, 0] for t in self.tracks])               # (T, 2)
            S = np.array([t.kf.P[:2, :2] + t.kf.R for t in self.tracks])        # (T, 2, 2)
            d = xy[None, :, :] - pos[:, None, :]                                # (T, K, 2)
            m2 = np.einsum("tki,tij,tkj->tk", d, np.linalg.inv(S), d)
            ok = (m2 <= cfg.gate_chi2) & (np.hypot(d[..., 0], d[..., 1]) <= cfg.gate_distance_m)
            cost = np.where(ok, m2, 1e6)
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols):
                if cost[i, j] >= 1e6:
                    continue
                t = self.tracks[i]
                t.kf.update(xy[j].reshape(2, 1))
                t.size, t.yaw = sizes[j], float(yaws[j])
                t.z = float(centers[j, 2]) if centers.shape[1] > 2 else 0.0
                t.hits += 1
                t.misses = 0
                t.last_stamp_ns = stamp_ns
                if t.hits >= cfg.min_hits:
                    t.confirmed = True
                det_track[j] = t.id
                matched_tracks.add(i)
        survivors = []
        for i, t in enumerate(self.tracks):
            t.age += 1
            if i not in matched_tracks:
                t.misses += 1
                coast = (stamp_ns - t.last_stamp_ns) * 1e-9
                if (not t.confirmed) or t.misses > cfg.max_misses or coast > cfg.max_coast_s:
                    self.deleted_ids.append(t.id)
                    continue
            survivors.append(t)
        self.tracks = survivors
        for j in np.flatnonzero(det_track < 0):
            t = Track(id=self.next_id, kf=self._new_filter(xy[j]), size=sizes[j],
                      yaw=float(yaws[j]), z=float(centers[j, 2]) if centers.shape[1] > 2
                      else 0.0, last_stamp_ns=stamp_ns, first_stamp_ns=stamp_ns,
                      confirmed=cfg.min_hits <= 1)
            self.next_id += 1
            self.tracks.append(t)
            det_track[j] = t.id
        return det_track

    def confirmed_tracks(self) -> list[Track]:
        """Tracks confirmed and updated or coasting within the death rules."""
        return [t for t in self.tracks if t.confirmed]
