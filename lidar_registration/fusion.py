"""Temporal fusion of the last K deskewed clouds (methods section 2, Mureşan et al.).

``Fused = P_K ∪ T_{K,K-1} P_{K-1} ∪ ...``: each older cloud is moved into the
sensor frame of the newest one with the ego-motion between their stamps,

    T_new_old = T_odom_sensor(t_new)^-1 T_odom_sensor(t_old),
    T_odom_sensor(t) = T_odom_base(t) T_base_sensor,

and the clouds are concatenated with an ``age`` field (0 = newest, 1 = the one
before, ...) so that density thresholds downstream can scale with the number of
fused frames. The window is bounded (``window_size`` clouds, ``max_age_s``); a
gap or a time jump in the input resets or trims it, and the returned events say
so. The core works on numpy structured arrays; ``nodes/temporal_fusion.py``
converts messages.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from lidar_registration import motion, se3

__all__ = ["FusedCloud", "PoseBuffer", "TemporalFusion", "TemporalFusionConfig"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class TemporalFusionConfig:
    """Parameters of the ``temporal_fusion`` node (ROS parameters of the same names)."""

    #: number of clouds fused (K, the newest included)
    window_size: int = 6
    #: clouds older than this relative to the newest are dropped (s)
    max_age_s: float = 1.0
    #: a gap between consecutive clouds longer than this resets the window (s)
    max_gap_s: float = 0.35
    #: name and type of the per-point age field added to the fused cloud
    age_field: str = "age"
    age_dtype: str = "uint8"
    #: ego-motion poses may be extrapolated this far past the odometry (s)
    max_extrapolation_s: float = 0.05
    #: the node waits up to this long (data time) for odometry to cover a cloud (s)
    max_wait_s: float = 0.2
    #: odometry kept (s)
    buffer_s: float = 5.0
    #: the vehicle frame of the odometry (child frame)
    base_frame: str = "base_link"
    #: true distance = odom_scale x odometry distance (calibration ``odom_scale``)
    odom_scale: float = 1.0
    #: point budget of the fused cloud: the newest clouds are fused while their total
    #: stays within it (the newest always), so a dense sensor fuses fewer frames than a
    #: sparse one (the `age` field tells how many); 0: no budget
    max_points: int = 400_000

    def __post_init__(self) -> None:
        if self.max_points < 0:
            raise ValueError("max_points must be >= 0")
        if self.window_size < 1:
            raise ValueError("window_size must be >= 1")
        if self.age_dtype not in ("uint8", "uint16"):
            raise ValueError("age_dtype must be 'uint8' or 'uint16'")
        if self.window_size > np.iinfo(self.age_dtype).max + 1:
            raise ValueError(f"window_size {self.window_size} does not fit {self.age_dtype}")
        for name in ("max_age_s", "max_gap_s", "buffer_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0")
        if self.max_extrapolation_s < 0.0 or self.max_wait_s < 0.0:
            raise ValueError("max_extrapolation_s and max_wait_s must be >= 0")
        if not 0.5 <= self.odom_scale <= 2.0:
            raise ValueError("odom_scale must be within [0.5, 2]")
        if not self.age_field:
            raise ValueError("age_field must not be empty")


class PoseBuffer:
    """Bounded buffer of ``T_odom_base`` samples with interpolation at any stamp.

    Interpolation is :class:`lidar_registration.se3.PoseTrajectory` (slerp + linear);
    beyond the newest sample the pose is extrapolated at the last velocity for at
    most ``max_extrapolation_ns``.
    """

    def __init__(self, buffer_s: float = 5.0, max_extrapolation_s: float = 0.05,
                 odom_scale: float = 1.0) -> None:
        self.odom_scale = float(odom_scale)
        self.buffer_ns = int(buffer_s * 1e9)
        self.max_extrapolation_ns = int(max_extrapolation_s * 1e9)
        self._stamps: deque[int] = deque()
        self._poses: deque[np.ndarray] = deque()
        self._traj: se3.PoseTrajectory | None = None

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def last_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp_ns: int, T_odom_base: np.ndarray) -> bool:
        """Add a pose (position scaled by ``odom_scale``); False (ignored) for a
        non-increasing stamp or a non-finite pose."""
        T = np.array(T_odom_base, dtype=float)
        T[:3, 3] *= self.odom_scale
        if not np.all(np.isfinite(T)) or (self._stamps and stamp_ns <= self._stamps[-1]):
            return False
        self._stamps.append(int(stamp_ns))
        self._poses.append(T)
        while len(self._stamps) > 2 and self._stamps[0] < stamp_ns - self.buffer_ns:
            self._stamps.popleft()
            self._poses.popleft()
        self._traj = None
        return True

    def clear(self) -> None:
        """Forget all poses."""
        self._stamps.clear()
        self._poses.clear()
        self._traj = None

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        """``T_odom_base`` at ``stamp_ns``, or None outside the (extrapolation-extended) span."""
        if not self._stamps:
            return None
        if stamp_ns < self._stamps[0] or stamp_ns > self._stamps[-1] + self.max_extrapolation_ns:
            return None
        if len(self._stamps) == 1:
            return self._poses[0].copy() if stamp_ns == self._stamps[0] else None
        if self._traj is None:
            self._traj = se3.PoseTrajectory.from_matrices(
                np.fromiter(self._stamps, np.int64, len(self._stamps)), np.array(self._poses))
        if stamp_ns <= self._stamps[-1]:
            return self._traj.pose_T(stamp_ns)
        T_a, T_b = self._poses[-2], self._poses[-1]
        rate = se3.se3_log(se3.invert_T(T_a) @ T_b) / (self._stamps[-1] - self._stamps[-2])
        return T_b @ se3.se3_exp(rate * (stamp_ns - self._stamps[-1]))


@dataclass
class FusedCloud:
    """The fused cloud: structured points in the newest sensor frame, plus bookkeeping."""

    points: np.ndarray            # structured array: the input fields + the age field
    stamp_ns: int                 # the newest cloud's stamp (the fused header stamp)
    frame_id: str
    n_frames: int
    stamps_ns: list[int] = field(default_factory=list)   # per age, newest first


@dataclass
class _Entry:
    stamp_ns: int
    frame_id: str
    array: np.ndarray
    T_odom_sensor: np.ndarray
    time_field: str | None
    time_convention: str | None
    point_stamps_ns: np.ndarray | None


class TemporalFusion:
    """Bounded window of the last K deskewed clouds, fused into the newest frame."""

    def __init__(self, config: TemporalFusionConfig | None = None) -> None:
        self.config = config or TemporalFusionConfig()
        self._window: deque[_Entry] = deque(maxlen=self.config.window_size)
        self.resets: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._window)

    def reset(self, reason: str = "reset") -> None:
        """Empty the window, counting ``reason``."""
        if self._window:
            self.resets[reason] = self.resets.get(reason, 0) + 1
        self._window.clear()

    def add(self, stamp_ns: int, frame_id: str, array: np.ndarray, T_odom_sensor: np.ndarray,
            time_field: str | None = None, time_convention: str | None = None,
            point_stamps_ns: np.ndarray | None = None) -> list[str]:
        """Add a deskewed cloud (structured array with x, y, z in ``frame_id`` at
        ``stamp_ns``) and the sensor pose at that stamp. Returns events (strings such as
        ``"time_jump: ..."``, ``"gap: ..."``, ``"layout_changed"``) describing resets/trims.
        """
        cfg = self.config
        events: list[str] = []
        if self._window:
            last = self._window[-1]
            if stamp_ns <= last.stamp_ns:
                events.append(f"time_jump: stamp {stamp_ns} not after {last.stamp_ns}, "
                              "window reset")
                self.reset("time_jump")
            elif stamp_ns - last.stamp_ns > cfg.max_gap_s * 1e9:
                events.append(f"gap: {(stamp_ns - last.stamp_ns) * 1e-9:.3f} s since the "
                              "previous cloud, window reset")
                self.reset("gap")
            elif last.frame_id != frame_id or last.array.dtype != array.dtype:
                events.append("layout_changed: frame or fields differ, window reset")
                self.reset("layout_changed")
        self._window.append(_Entry(int(stamp_ns), frame_id, np.array(array, copy=True),
                                   np.asarray(T_odom_sensor, float).copy(), time_field,
                                   time_convention, point_stamps_ns))
        max_age_ns = cfg.max_age_s * 1e9
        n_old = 0
        while len(self._window) > 1 and stamp_ns - self._window[0].stamp_ns > max_age_ns:
            self._window.popleft()
            n_old += 1
        if n_old:
            events.append(f"trimmed {n_old} cloud(s) older than {cfg.max_age_s} s")
            self.resets["max_age"] = self.resets.get("max_age", 0) + n_old
        return events

    def fuse(self) -> FusedCloud | None:
        """The fused cloud of the current window (None when empty)."""
        if not self._window:
            return None
        cfg = self.config
        newest = self._window[-1]
        base = newest.array.dtype
        names = list(base.names)
        tf = newest.time_field if newest.time_convention == "relative" else None
        formats = [base.fields[n][0] for n in names]
        if tf in names and formats[names.index(tf)].kind == "u" and len(self._window) > 1:
            # older clouds have negative offsets from the newest stamp: signed, same size
            formats[names.index(tf)] = motion._signed_like(formats[names.index(tf)])
        offsets = [base.fields[n][1] for n in names]
        itemsize = base.itemsize
        if cfg.age_field not in names:
            names = names + [cfg.age_field]
            formats.append(np.dtype(cfg.age_dtype))
            offsets.append(base.itemsize)
            itemsize += np.dtype(cfg.age_dtype).itemsize
        out_dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                              "itemsize": itemsize})
        names = list(base.names)
        entries = list(reversed(self._window))              # newest first
        if cfg.max_points:
            total, keep = 0, 0
            for e in entries:
                total += len(e.array)
                if keep and total > cfg.max_points:
                    break
                keep += 1
            entries = entries[:keep]
        sizes = [len(e.array) for e in entries]
        out = np.empty(sum(sizes), dtype=out_dtype)
        T_new_odom = se3.invert_T(newest.T_odom_sensor)
        pos = 0
        stamps = []
        for age, (entry, n) in enumerate(zip(entries, sizes, strict=True)):
            arr = entry.array
            if arr.dtype != base:                          # (reset on layout change)
                continue
            chunk = out[pos:pos + n]
            for name in names:
                chunk[name] = arr[name]
            if age:
                T = T_new_odom @ entry.T_odom_sensor
                xyz = np.column_stack((arr["x"], arr["y"], arr["z"])).astype(np.float64)
                moved = xyz @ T[:3, :3].T + T[:3, 3]
                chunk["x"] = moved[:, 0]
                chunk["y"] = moved[:, 1]
                chunk["z"] = moved[:, 2]
                if tf and entry.time_field == tf and entry.point_stamps_ns is not None:
                    rel_ns = entry.point_stamps_ns - newest.stamp_ns
                    ftype = out_dtype.fields[tf][0]
                    if ftype.kind == "f":
                        chunk[tf] = rel_ns * 1e-9
                    else:
                        info = np.iinfo(ftype)
                        chunk[tf] = np.clip(rel_ns, info.min, info.max)
            chunk[cfg.age_field] = age
            stamps.append(entry.stamp_ns)
            pos += n
        return FusedCloud(out[:pos], newest.stamp_ns, newest.frame_id, len(stamps), stamps)
