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
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import motion, se3
from lidar_registration.msgs import pointcloud2 as pc2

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
    #: sparse one (the `age` field tells how many); 0: no budget. 100,000: a 4layer fuses
    #: K = 6, a VLP-16 3-4 (48-64 layers, an HDL-64's density), an HDL-64 1 (docs/MOTION.md)
    max_points: int = 100_000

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

    Samples come as 4x4 poses (:meth:`add`) or as an Odometry message's unit quaternion
    and position (:meth:`add_quat`, the node's path): those become matrices only when a
    query needs them (two per cloud, in one batch, instead of a ``Rotation`` per message),
    with the same numbers as ``add(stamp, msgs.convert.pose_to_matrix(pose))``.
    """

    def __init__(self, buffer_s: float = 5.0, max_extrapolation_s: float = 0.05,
                 odom_scale: float = 1.0) -> None:
        self.odom_scale = float(odom_scale)
        self.buffer_ns = int(buffer_s * 1e9)
        self.max_extrapolation_ns = int(max_extrapolation_s * 1e9)
        self._stamps: deque[int] = deque()
        # per sample: the 4x4 pose, or (unit quaternion, scaled position) of add_quat until a
        # query turns it into the pose (_pose_pair)
        self._poses: deque[np.ndarray | tuple[np.ndarray, np.ndarray]] = deque()
        self._stamps_arr: np.ndarray | None = None     # self._stamps as an array (cached)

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
        self._append(stamp_ns, T)
        return True

    def add_quat(self, stamp_ns: int, unit_quat_xyzw: np.ndarray, position: np.ndarray
                 ) -> bool:
        """:meth:`add` of the pose ``(unit quaternion, position)`` of an Odometry message,
        ``unit_quat_xyzw`` normalised as ``msgs.convert.pose_to_matrix`` does
        (:func:`lidar_registration.se3.normalized_quat`): the same buffer contents as
        ``add(stamp, pose_to_matrix(pose))``, the matrix made when a query needs it."""
        q = np.array(unit_quat_xyzw, dtype=float).reshape(4)
        t = np.array(position, dtype=float).reshape(3)
        t *= self.odom_scale
        if (not (np.isfinite(t).all() and np.isfinite(q).all())
                or (self._stamps and stamp_ns <= self._stamps[-1])):
            return False
        self._append(stamp_ns, (q, t))
        return True

    def _append(self, stamp_ns: int, pose: np.ndarray | tuple[np.ndarray, np.ndarray]) -> None:
        self._stamps.append(int(stamp_ns))
        self._poses.append(pose)
        while len(self._stamps) > 2 and self._stamps[0] < stamp_ns - self.buffer_ns:
            self._stamps.popleft()
            self._poses.popleft()
        self._stamps_arr = None

    def clear(self) -> None:
        """Forget all poses."""
        self._stamps.clear()
        self._poses.clear()
        self._stamps_arr = None

    def _pose_pair(self, k: int) -> tuple[np.ndarray, Rotation]:
        """``(T (2, 4, 4), rotations)`` of samples k, k + 1: the poses (add_quat's made and
        kept, :meth:`_matrix`) and ``Rotation.from_matrix`` of their rotation blocks,
        without its orthogonality test when both were just made from unit quaternions (a
        matrix of add() goes through from_quat(from_matrix(.)) back to itself only
        approximately, so a pair with one takes the validated from_matrix)."""
        fresh = isinstance(self._poses[k], tuple) and isinstance(self._poses[k + 1], tuple)
        T = np.array([self._matrix(k), self._matrix(k + 1)])
        return T, Rotation.from_matrix(T[:, :3, :3], assume_valid=fresh)

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        """``T_odom_base`` at ``stamp_ns``, or None outside the (extrapolation-extended) span."""
        if not self._stamps:
            return None
        if stamp_ns < self._stamps[0] or stamp_ns > self._stamps[-1] + self.max_extrapolation_ns:
            return None
        if len(self._stamps) == 1:
            if stamp_ns != self._stamps[0]:
                return None
            pose = self._poses[0]
            if isinstance(pose, tuple):
                pose = self._matrix(0)
            return pose.copy()
        if self._stamps_arr is None:
            self._stamps_arr = np.fromiter(self._stamps, np.int64, len(self._stamps))
        if stamp_ns <= self._stamps[-1]:
            # the bracketing pair only: the interpolation of the whole buffer at this stamp
            # uses just these two samples, and gives the same numbers (per-sample quaternions
            # and per-segment deltas are computed independently of the others)
            k = int(np.searchsorted(self._stamps_arr, stamp_ns, side="right")) - 1
            k = min(max(k, 0), len(self._stamps_arr) - 2)
            T, rot = self._pose_pair(k)
            traj = se3.PoseTrajectory(self._stamps_arr[k:k + 2], rot, T[:, :3, 3])
            return traj.pose_T(stamp_ns)
        T, _ = self._pose_pair(len(self._stamps) - 2)
        T_a, T_b = T[0], T[1]
        rate = se3.se3_log(se3.invert_T(T_a) @ T_b) / (self._stamps[-1] - self._stamps[-2])
        return T_b @ se3.se3_exp(rate * (stamp_ns - self._stamps[-1]))

    def _matrix(self, k: int) -> np.ndarray:
        """Sample k as a 4x4 pose (an add_quat sample made and kept)."""
        pose = self._poses[k]
        if isinstance(pose, tuple):
            R, _ = se3.rotations_of_unit_quats(pose[0][None, :])
            T = np.eye(4)
            T[:3, :3] = R[0]
            T[:3, 3] = pose[1]
            self._poses[k] = pose = T
        return pose


def _copy_row_bytes(dst: np.ndarray, src: np.ndarray) -> None:
    """The first ``src.itemsize`` bytes of every element of ``dst`` (a contiguous structured
    array of the same length, items at least as large) = the bytes of ``src``'s element:
    one copy of ``V<itemsize>`` items (a byte-wise (n, itemsize) uint8 copy is ~3x slower)."""
    k = src.dtype.itemsize
    if dst.dtype.itemsize == k:
        dst.view(np.uint8)[...] = src.view(np.uint8)
        return
    head = np.dtype({"names": ["b"], "formats": [f"V{k}"], "offsets": [0],
                     "itemsize": dst.dtype.itemsize})
    dst.view(head)["b"] = src.view(f"V{k}")


@dataclass
class FusedCloud:
    """The fused cloud: structured points in the newest sensor frame, plus bookkeeping."""

    points: np.ndarray            # structured array: the input fields + the age field
    stamp_ns: int                 # the newest cloud's stamp (the fused header stamp)
    frame_id: str
    n_frames: int
    stamps_ns: list[int] = field(default_factory=list)   # per age, newest first
    #: every point's x, y, z finite (PointCloud2 ``is_dense``); None: not known
    is_dense: bool | None = None


@dataclass
class _Entry:
    stamp_ns: int
    frame_id: str
    array: np.ndarray
    T_odom_sensor: np.ndarray
    time_field: str | None
    time_convention: str | None
    point_stamps_ns: np.ndarray | None
    _xyz: np.ndarray | None = None          # (3, n) float64 x, y, z rows (built once)
    _template: np.ndarray | None = None     # the array in the fused dtype (built once)
    _dense: bool | None = None              # all x, y, z finite (checked once)

    _max_abs: float | None = None           # max |x|, |y|, |z| of a dense cloud (once)

    def dense(self) -> bool:
        """Whether every x, y, z of the cloud is finite (checked once per cloud)."""
        if self._dense is None:
            self._dense = bool(len(self.array) == 0 or pc2._all_finite_xyz(self.array))
        return self._dense

    def moved_stays_finite(self, T: np.ndarray) -> bool:
        """A dense cloud moved by ``T`` is certainly finite in float32 (``|R p + t| <=
        sqrt(3) max|p| + |t|`` well below the float32 range): no pass over the points."""
        if not self.dense():
            return False
        if self._max_abs is None:
            self._max_abs = float(np.abs(self.xyz_rows()).max()) if len(self.array) else 0.0
        tx, ty, tz = T[:3, 3].tolist()            # (a bound: no BLAS call for 3 numbers)
        return math.sqrt(3.0) * self._max_abs + math.sqrt(tx * tx + ty * ty + tz * tz) < 1e38

    def xyz_rows(self) -> np.ndarray:
        """x, y, z as (3, n) float64 rows (the cloud's own frame), converted once per cloud."""
        if self._xyz is None:
            xyz = np.empty((3, len(self.array)))
            xyz[0] = self.array["x"]
            xyz[1] = self.array["y"]
            xyz[2] = self.array["z"]
            self._xyz = xyz
        return self._xyz

    def _bytes_match(self, out_dtype: np.dtype, names: list[str]) -> bool:
        """The cloud's fields at the same offsets and types in ``out_dtype`` (the fused ones
        appended): its elements are the first bytes of the fused ones."""
        a = self.array
        return bool(a.flags.c_contiguous and len(a) and all(
            out_dtype.fields[n][:2] == a.dtype.fields[n][:2] for n in names))

    def template(self, out_dtype: np.dtype, names: list[str]) -> np.ndarray:
        """The cloud's fields in the fused dtype (the added age field zero), built once."""
        if self._template is None or self._template.dtype != out_dtype:
            a = self.array
            tmpl = np.zeros(len(a), dtype=out_dtype)
            if self._bytes_match(out_dtype, names):
                _copy_row_bytes(tmpl, a)    # same fields at the same offsets: the bytes
            else:
                for name in names:
                    tmpl[name] = a[name]
            self._template = tmpl
        return self._template

    def fill(self, chunk: np.ndarray, names: list[str]) -> None:
        """``chunk`` (the fused dtype) = :meth:`template` except the bytes past the cloud's
        own, which the caller sets (the age field): the newest cloud straight from its
        array, the template made only once it is fused as an older one."""
        if self._template is None and self._bytes_match(chunk.dtype, names):
            _copy_row_bytes(chunk, self.array)
        else:
            chunk.view(np.uint8)[...] = self.template(chunk.dtype, names).view(np.uint8)


class TemporalFusion:
    """Bounded window of the last K deskewed clouds, fused into the newest frame."""

    def __init__(self, config: TemporalFusionConfig | None = None) -> None:
        self.config = config or TemporalFusionConfig()
        self._window: deque[_Entry] = deque(maxlen=self.config.window_size)
        self.resets: dict[str, int] = {}
        self._dtypes: dict[tuple[np.dtype, str | None], np.dtype] = {}   # _fused_dtype's

    def _fused_dtype(self, base: np.dtype, signed_time_field: str | None) -> np.dtype:
        """The fused point dtype: ``base``'s fields (``signed_time_field``, an unsigned
        relative time field of clouds fused with older ones, as the signed type of the same
        size: older clouds have negative offsets from the newest stamp) + the age field."""
        key = (base, signed_time_field)
        out = self._dtypes.get(key)
        if out is not None:
            return out
        cfg = self.config
        names = list(base.names)
        tf = signed_time_field
        formats = [base.fields[n][0] for n in names]
        if tf in names and formats[names.index(tf)].kind == "u":
            formats[names.index(tf)] = motion._signed_like(formats[names.index(tf)])
        offsets = [base.fields[n][1] for n in names]
        itemsize = base.itemsize
        if cfg.age_field not in names:
            names = names + [cfg.age_field]
            formats.append(np.dtype(cfg.age_dtype))
            offsets.append(base.itemsize)
            itemsize += np.dtype(cfg.age_dtype).itemsize
        out = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                        "itemsize": itemsize})
        if len(self._dtypes) > 16:
            self._dtypes.clear()
        self._dtypes[key] = out
        return out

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
        self._window.append(_Entry(int(stamp_ns), frame_id, pc2.copy_points(array),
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
        out_dtype = self._fused_dtype(base, tf if len(self._window) > 1 else None)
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
        # chunks are filled by a raw byte copy of each cloud (a structured assignment, even
        # between equal dtypes, is ~20x slower than the bytes): the newest from its array,
        # the older ones from their cached template
        T_new_odom = se3.invert_T(newest.T_odom_sensor)
        n_max = max(sizes[1:], default=0)
        col = np.empty(n_max)               # scratch: one moved coordinate of one cloud
        tmp = np.empty(n_max)
        rel = np.empty(n_max, np.int64)     # scratch: time offsets from the newest stamp
        pos = 0
        stamps = []
        dense = True
        xyz_types = [out_dtype.fields[c][0] for c in "xyz"]
        for age, (entry, n) in enumerate(zip(entries, sizes, strict=True)):
            arr = entry.array
            if arr.dtype != base:                          # (reset on layout change)
                continue
            chunk = out[pos:pos + n]
            if age:
                chunk.view(np.uint8)[...] = entry.template(out_dtype, names).view(np.uint8)
                T = T_new_odom @ entry.T_odom_sensor
                # finite as stored: the extremes of each row (NaN propagates) in the field
                # type, unless a dense cloud certainly stays finite
                check = bool(dense and n and not entry.moved_stays_finite(T))
                xyz = entry.xyz_rows()
                o, t = col[:n], tmp[:n]
                for i, c in enumerate("xyz"):
                    # T[i, :3] @ xyz + T[i, 3] element-wise, in the order ((x + y) + z) + t:
                    # a BLAS product of this shape is no faster single-threaded, and with
                    # its threads on a loaded machine it costs ~10x the CPU time
                    np.multiply(xyz[0], T[i, 0], out=o)
                    np.multiply(xyz[1], T[i, 1], out=t)
                    o += t
                    np.multiply(xyz[2], T[i, 2], out=t)
                    o += t
                    o += T[i, 3]
                    chunk[c] = o
                    if check and dense:
                        with np.errstate(over="ignore", invalid="ignore"):
                            dense = bool(np.isfinite(np.array(
                                [o.max(), o.min()]).astype(xyz_types[i])).all())
                if tf and entry.time_field == tf and entry.point_stamps_ns is not None:
                    r = rel[:n]
                    np.subtract(entry.point_stamps_ns, newest.stamp_ns, out=r)
                    ftype = out_dtype.fields[tf][0]
                    if ftype.kind == "f":
                        np.multiply(r, 1e-9, out=o)
                        chunk[tf] = o
                    else:
                        info = np.iinfo(ftype)
                        chunk[tf] = np.clip(r, info.min, info.max)
            else:
                entry.fill(chunk, names)
                dense = dense and entry.dense()
            chunk[cfg.age_field] = age
            stamps.append(entry.stamp_ns)
            pos += n
        return FusedCloud(out[:pos], newest.stamp_ns, newest.frame_id, len(stamps), stamps,
                          is_dense=dense)
