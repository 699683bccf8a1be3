"""Load the simulator's ground truth (``DIR/truth/``, see docs/SIMULATOR.md).

``truth = load_truth("run/truth")`` (or the drive folder holding ``truth/``) gives the true
poses (``pose_at``), per-scan per-point truth (``scan(k)``, ``scan_by_stamp``) including the
noise-free hit points in ENU, the object boxes, planes, calibration, outages and origin.
Independent of the algorithms: only numpy / scipy / yaml / json here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

LABEL_GROUND = 0
LABEL_STATIC = 1
LABEL_OBJECT_BASE = 1000

__all__ = ["LABEL_GROUND", "LABEL_OBJECT_BASE", "LABEL_STATIC", "ScanTruth", "Truth",
           "calibration_matrix", "load_truth", "read_tum"]


def read_tum(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM file -> (stamps_ns int64 (parsed exactly), positions (N, 3), quats xyzw (N, 4))."""
    stamps, rows = [], []
    with open(path) as f:
        for line in f:
            if not line.strip() or line.startswith("#"):
                continue
            parts = line.split()
            sec, _, frac = parts[0].partition(".")
            stamps.append(int(sec) * 1_000_000_000 + int((frac + "000000000")[:9]))
            rows.append([float(v) for v in parts[1:8]])
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    return np.asarray(stamps, np.int64), arr[:, :3], arr[:, 3:7]


def calibration_matrix(calib: dict) -> np.ndarray:
    """T_base_lidar from a calibration dict (DEVELOPING.md format)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", calib["boresight_rpy_deg"], degrees=True).as_matrix()
    T[:3, 3] = calib["lever_arm_m"]
    return T


class _PoseTrack:
    """Slerp + linear interpolation of a TUM track (times relative to its first stamp)."""

    def __init__(self, stamps_ns, positions, quats):
        self.t0 = int(stamps_ns[0])
        self.stamps_ns = stamps_ns
        self.t = (stamps_ns - self.t0) * 1e-9
        self.positions = positions
        self.rotations = Rotation.from_quat(quats)
        self._slerp = Slerp(self.t, self.rotations)

    def __call__(self, stamps_ns):
        t = (np.asarray(stamps_ns, dtype=np.int64) - self.t0) * 1e-9
        if np.any(t < self.t[0] - 1e-9) or np.any(t > self.t[-1] + 1e-9):
            raise ValueError("stamp outside the truth trajectory "
                             f"[{self.stamps_ns[0]}, {self.stamps_ns[-1]}] ns")
        t = np.clip(t, self.t[0], self.t[-1])
        pos = np.column_stack([np.interp(t, self.t, self.positions[:, i]) for i in range(3)])
        return self._slerp(t), pos


@dataclass
class ScanTruth:
    """Per-point truth of one published scan (same point order as the cloud)."""

    index: int
    stamp_ns: int                  # header stamp (LiDAR clock)
    start_true_ns: int             # sweep start (true clock)
    point_stamps_ns: np.ndarray    # (N,) true clock
    true_range_m: np.ndarray       # (N,) noise-free range
    label: np.ndarray              # (N,) 0 ground, 1 static, >= 1000 object id + 1000
    hit_enu: np.ndarray            # (N, 3) noise-free hit points, ENU
    objects: list                  # boxes at the sweep mid-time

    def __len__(self) -> int:
        return len(self.true_range_m)


class Truth:
    """The truth folder of one simulated drive."""

    def __init__(self, truth_dir):
        d = Path(truth_dir)
        if not (d / "scenario.json").exists() and (d / "truth" / "scenario.json").exists():
            d = d / "truth"
        if not (d / "scenario.json").exists():
            raise FileNotFoundError(f"no simulator truth (scenario.json) in {truth_dir}")
        self.dir = d
        self.scenario = json.loads((d / "scenario.json").read_text())
        self.origin = self.scenario["origin"]
        self.planes = self.scenario.get("planes", [])
        self.topics = self.scenario.get("topics", {})
        self.gnss_outages_ns = [tuple(x) for x in self.scenario.get("gnss_outages_ns", [])]
        self.calibration_true = yaml.safe_load((d / "calibration_true.yaml").read_text())
        self.calibration_nominal = yaml.safe_load((d / "calibration_nominal.yaml").read_text())
        self._base = _PoseTrack(*read_tum(d / "poses_base.tum"))
        self._lidar = _PoseTrack(*read_tum(d / "poses_lidar.tum"))
        with np.load(d / "points_truth.npz") as z:
            self._pts = {k: z[k] for k in z.files}
        self.scan_stamps_ns = self._pts["scan_stamps_ns"]
        self.offsets = self._pts["offsets"]
        self.point_stamps_ns = self._pts["point_stamps_ns"]
        self.true_range_m = self._pts["true_range_m"].astype(np.float64)
        self.label = self._pts["label"]
        self._objects = json.loads((d / "objects.json").read_text())
        cp = d / "control_points.json"
        self.control_points = json.loads(cp.read_text()) if cp.exists() else {
            "targets": [], "observations": []}
        self._scene = None

    # --- metadata ---
    @property
    def n_scans(self) -> int:
        """Number of published scans."""
        return len(self.scan_stamps_ns)

    @property
    def lidar_clock_offset_ns(self) -> int:
        """t_true = t_lidar + offset."""
        return int(round(self.calibration_true["lidar_clock_offset_s"] * 1e9))

    @property
    def T_base_lidar(self) -> np.ndarray:
        """True LiDAR mounting."""
        return calibration_matrix(self.calibration_true)

    @property
    def T_base_lidar_nominal(self) -> np.ndarray:
        """The nominal (slightly wrong) mounting a user starts from."""
        return calibration_matrix(self.calibration_nominal)

    @property
    def gnss_lever_arm_m(self) -> np.ndarray:
        """True antenna position in base_link."""
        return np.asarray(self.calibration_true["gnss_lever_arm_m"], float)

    @property
    def poses_stamps_ns(self) -> np.ndarray:
        """Stamps of the truth trajectory samples."""
        return self._base.stamps_ns

    def in_outage(self, stamps_ns) -> np.ndarray:
        """True where a (true-clock) stamp falls in a GNSS outage."""
        s = np.asarray(stamps_ns, np.int64)
        out = np.zeros(s.shape, bool)
        for a, b in self.gnss_outages_ns:
            out |= (s >= a) & (s <= b)
        return out

    # --- poses ---
    def pose_at(self, stamps_ns, frame: str = "base") -> tuple[Rotation, np.ndarray]:
        """True (R_map_frame, t_map_frame (N, 3)) at true-clock stamps; frame base|lidar."""
        if frame == "base":
            return self._base(np.atleast_1d(stamps_ns))
        if frame == "lidar":
            return self._lidar(np.atleast_1d(stamps_ns))
        raise ValueError(f"frame must be 'base' or 'lidar', got {frame!r}")

    def T_map(self, stamps_ns, frame: str = "base") -> np.ndarray:
        """True poses as (N, 4, 4) matrices."""
        R, t = self.pose_at(stamps_ns, frame)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = R.as_matrix()
        T[:, :3, 3] = t
        return T

    # --- scans ---
    def scan_index(self, stamp_ns: int, tolerance_ns: int = 1_000_000) -> int | None:
        """Index of the scan whose header stamp (LiDAR clock) is within tolerance."""
        if self.n_scans == 0:
            return None
        k = int(np.argmin(np.abs(self.scan_stamps_ns - int(stamp_ns))))
        return k if abs(int(self.scan_stamps_ns[k]) - int(stamp_ns)) <= tolerance_ns else None

    def ray_directions_lidar(self, k: int) -> np.ndarray:
        """Exact unit ray directions (LiDAR frame) of scan k, from the firing pattern."""
        lid = self.scenario["lidar"]
        a, b = self.offsets[k], self.offsets[k + 1]
        start = int(self._pts["scan_start_true_ns"][k])
        rel = (self.point_stamps_ns[a:b] - start) * 1e-9
        az = lid["azimuth_start_rad"] - lid["azimuth_span_rad"] * rel / lid["sweep_duration_s"]
        el = np.radians(np.asarray(lid["elevations_deg_firing_order"]))[self._pts["laser"][a:b]]
        return np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    def hit_enu(self, k: int) -> np.ndarray:
        """Noise-free hit points of scan k in ENU (stored, or rebuilt from the true LiDAR
        poses at the point times x the ray direction x the true range)."""
        a, b = self.offsets[k], self.offsets[k + 1]
        if "hit_enu" in self._pts:
            return self._pts["hit_enu"][a:b]
        return self.reconstruct_hit_enu(k)

    def reconstruct_hit_enu(self, k: int) -> np.ndarray:
        """Hit points rebuilt from poses (never the stored hit_enu)."""
        a, b = self.offsets[k], self.offsets[k + 1]
        R, t = self.pose_at(self.point_stamps_ns[a:b], "lidar")
        return t + R.apply(self.ray_directions_lidar(k) * self.true_range_m[a:b, None])

    def hit_lidar_at_start(self, k: int) -> np.ndarray:
        """Noise-free points of scan k expressed in the LiDAR frame at the sweep start
        (what a perfect deskew to the header stamp produces)."""
        R, t = self.pose_at([int(self._pts["scan_start_true_ns"][k])], "lidar")
        return R.inv().apply(self.hit_enu(k) - t[0])

    def scan(self, k: int) -> ScanTruth:
        """Truth of scan k (0-based, in publication order)."""
        if not 0 <= k < self.n_scans:
            raise IndexError(f"scan {k} out of range [0, {self.n_scans})")
        a, b = self.offsets[k], self.offsets[k + 1]
        return ScanTruth(k, int(self.scan_stamps_ns[k]), int(self._pts["scan_start_true_ns"][k]),
                         self.point_stamps_ns[a:b], self.true_range_m[a:b], self.label[a:b],
                         self.hit_enu(k), self._objects[k]["objects"])

    def scan_by_stamp(self, stamp_ns: int, tolerance_ns: int = 1_000_000) -> ScanTruth | None:
        """Truth of the scan with this header stamp (LiDAR clock), or None."""
        k = self.scan_index(stamp_ns, tolerance_ns)
        return None if k is None else self.scan(k)

    def objects(self, k: int) -> list:
        """Object boxes of scan k (dicts: id, class, center_enu, size_lwh, yaw_rad,
        velocity_enu, moving, n_returns), at the sweep's mid-time."""
        return self._objects[k]["objects"]

    def scene_mesh(self):
        """The static scene (open3d TriangleMesh, ENU) and its per-triangle labels."""
        if self._scene is None:
            import open3d as o3d
            mesh = o3d.io.read_triangle_mesh(str(self.dir / "scene.ply"))
            self._scene = (mesh, np.load(self.dir / "scene_labels.npy"))
        return self._scene

    def all_hits_enu(self, label_filter=None) -> tuple[np.ndarray, np.ndarray]:
        """All scans' hit points (N, 3) and labels; optionally only labels in label_filter."""
        pts = np.concatenate([self.hit_enu(k) for k in range(self.n_scans)]) if \
            self.n_scans else np.zeros((0, 3))
        lab = self.label
        if label_filter is not None:
            keep = np.isin(lab, list(label_filter))
            return pts[keep], lab[keep]
        return pts, lab


def load_truth(truth_dir) -> Truth:
    """Load ``DIR/truth`` (or ``DIR`` itself)."""
    return Truth(truth_dir)
