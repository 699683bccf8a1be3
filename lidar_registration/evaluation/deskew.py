"""Deskew and temporal-fusion metrics against the simulator truth.

Reads ``run_dir/output.mcap`` (the recorded input ``/points`` and the outputs
``points/deskewed``, ``points/fused``) and the truth (``evaluation.truth``).

Pairing (DEVELOPING.md): a derived cloud is paired with its truth scan through its
per-point times (``point_stamps_ns`` + the true LiDAR clock offset == the truth's
per-point true-clock stamps, same count and order); a cloud without a time field
falls back to the scan with the same number of points nearest in time.

Metrics (all metres, RMS over points):

- ``deskew.rmse_m``: each deskewed point vs its noise-free hit point expressed in the
  sensor frame at the cloud's target time (its header stamp), *with the simulated
  range noise of that point removed* (the noise is the measured minus the true range,
  along the beam, carried into the target frame with the true motion): the error
  of the motion correction alone. ``deskew.raw_rmse_m``: the same for the
  uncorrected input cloud. ``deskew.p95_m`` / ``deskew.raw_p95_m``: 95th percentiles.
- ``deskew.rmse_incl_noise_m``: the literal deskewed-vs-noise-free-hit figure (sensor
  range noise included); ``deskew.range_noise_rmse_m``: that noise alone.
- ``fusion.static_rmse_m``: fused points on static structure (truth label 1), mapped
  with the true sensor pose at the fused stamp, vs the truth surface (distance to the
  scene mesh); ``fusion.static_rmse_ground_m`` likewise for ground points;
  ``fusion.frames_median``: frames per fused cloud.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["compute", "deskew_errors", "match_scan"]

log = logging.getLogger(__name__)

MATCH_TOLERANCE_NS = 2_000
MAX_FUSED_EVALUATED = 12
FUSED_POINT_STRIDE = 3


def _topic(topics: dict[str, Any], suffix: str) -> str | None:
    hits = sorted(t for t in topics if t == suffix or t.endswith("/" + suffix.lstrip("/")))
    return hits[0] if hits else None


def match_scan(truth: Any, times_true_ns: np.ndarray | None, n_points: int,
               header_true_ns: int) -> int | None:
    """Index of the truth scan a derived cloud (or a part of one) came from, or None.

    With per-point times: the scan whose per-point true stamps equal them (same count).
    Without: the scan of the same size whose sweep start is nearest the header stamp.
    """
    starts = truth._pts.get("scan_start_true_ns", None)
    if starts is None:
        starts = truth.scan_stamps_ns + truth.lidar_clock_offset_ns
    counts = np.diff(truth.offsets)
    if times_true_ns is not None and len(times_true_ns):
        t_min = int(np.min(times_true_ns))
        k = int(np.searchsorted(starts, t_min, side="right")) - 1
        for cand in (k, k - 1, k + 1):
            if 0 <= cand < truth.n_scans and counts[cand] == n_points:
                a, b = truth.offsets[cand], truth.offsets[cand + 1]
                if np.max(np.abs(truth.point_stamps_ns[a:b] - times_true_ns)) <= \
                        MATCH_TOLERANCE_NS:
                    return cand
        return None
    same = np.flatnonzero(counts == n_points)
    if not len(same):
        return None
    return int(same[np.argmin(np.abs(starts[same] - header_true_ns))])


def _xyz(arr: np.ndarray) -> np.ndarray:
    return np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float64)


def deskew_errors(truth: Any, k: int, points_lidar: np.ndarray, raw_lidar: np.ndarray,
                  target_true_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point errors of scan ``k``: ``(motion-only, including range noise, noise)``.

    ``points_lidar``: the cloud to assess (deskewed, or the raw cloud itself);
    ``raw_lidar``: the measured points (for the range noise); both in scan order.
    """
    sc = truth.scan(k)
    R_t, t_t = truth.pose_at([int(target_true_ns)], "lidar")
    hit_target = R_t.inv().apply(sc.hit_enu - t_t[0])                 # noise-free, target
    r_meas = np.linalg.norm(raw_lidar, axis=1)
    noise = r_meas - sc.true_range_m
    beam = raw_lidar / np.where(r_meas > 0, r_meas, 1.0)[:, None]
    R_i, _ = truth.pose_at(sc.point_stamps_ns, "lidar")
    noise_target = (R_t.inv() * R_i).apply(beam * noise[:, None])
    incl = np.linalg.norm(points_lidar - hit_target, axis=1)
    motion = np.linalg.norm(points_lidar - hit_target - noise_target, axis=1)
    return motion, incl, np.abs(noise)


def _rms(v: list[np.ndarray]) -> float | None:
    if not v:
        return None
    x = np.concatenate(v)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2))) if len(x) else None


def _p95(v: list[np.ndarray]) -> float | None:
    if not v:
        return None
    x = np.concatenate(v)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, 95)) if len(x) else None


def compute(run_dir: str | Path, truth: Any) -> dict[str, Any]:
    """Deskew and fusion metrics of a processed run (see the module docstring)."""
    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import pointcloud2 as pc2

    bag_path = Path(run_dir) / "output.mcap"
    reader = BagReader(bag_path)
    topics = reader.topics()
    raw_topic = truth.topics.get("points", "/points") if isinstance(truth.topics, dict) \
        else "/points"
    if raw_topic not in topics:
        raw_topic = "/points" if "/points" in topics else None
    desk_topic = _topic(topics, "points/deskewed")
    fused_topic = _topic(topics, "points/fused")
    if desk_topic is None and fused_topic is None:
        return {}
    off = truth.lidar_clock_offset_ns
    raw_by_scan: dict[int, np.ndarray] = {}
    out: dict[str, Any] = {}
    motion_e, incl_e, noise_e, raw_e = [], [], [], []
    n_desk = n_paired = 0
    fused_msgs = []
    wanted = [t for t in (raw_topic, desk_topic, fused_topic) if t]
    for bm in reader.messages(topics=wanted):
        if bm.topic == raw_topic:
            msg = bm.message()
            k = truth.scan_index(int(msg.header.stamp.sec) * 10**9 + msg.header.stamp.nanosec)
            if k is not None:
                raw_by_scan[k] = _xyz(pc2.read_points(msg).reshape(-1))
            continue
        if bm.topic == fused_topic:
            fused_msgs.append(bm)
            continue
        msg = bm.message()
        n_desk += 1
        arr = pc2.read_points(msg).reshape(-1)
        header_ns = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
        times = pc2.point_stamps_ns(msg, arr)
        t_true = None if times.stamps_ns is None else times.stamps_ns + off
        k = match_scan(truth, t_true, len(arr), header_ns + off)
        if k is None or k not in raw_by_scan:
            continue
        n_paired += 1
        raw = raw_by_scan[k]
        target = header_ns + off
        m, i, nz = deskew_errors(truth, k, _xyz(arr), raw, target)
        r, _, _ = deskew_errors(truth, k, raw, raw, target)
        motion_e.append(m)
        incl_e.append(i)
        noise_e.append(nz)
        raw_e.append(r)
    if desk_topic is not None:
        out.update({
            "deskew.rmse_m": _rms(motion_e), "deskew.raw_rmse_m": _rms(raw_e),
            "deskew.p95_m": _p95(motion_e), "deskew.raw_p95_m": _p95(raw_e),
            "deskew.rmse_incl_noise_m": _rms(incl_e),
            "deskew.range_noise_rmse_m": _rms(noise_e),
            "deskew.clouds": n_desk, "deskew.clouds_paired": n_paired,
        })
    if fused_topic is not None and fused_msgs:
        out.update(_fusion_metrics(truth, fused_msgs, off))
    return out


def _fusion_metrics(truth: Any, fused_msgs: list, off: int) -> dict[str, Any]:
    import open3d as o3d

    from lidar_registration.evaluation.truth import LABEL_GROUND, LABEL_STATIC
    from lidar_registration.msgs import pointcloud2 as pc2

    mesh, _labels = truth.scene_mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    # evaluate a spread of the fuller half of the fused clouds (those with at least the
    # median frame count: a full window, or under the point budget the 3-4 frames of a
    # VLP-16, whose scans vary in size; output.mcap holds one fused cloud in 10)
    frames = []
    for bm in fused_msgs:
        msg = bm.message()
        arr = pc2.read_points(msg).reshape(-1)
        frames.append((int(arr["age"].max()) + 1 if len(arr) and "age" in arr.dtype.names
                       else 0, bm))
    if not frames:
        return {}
    fuller = np.median([f for f, _ in frames])
    chosen = [bm for f, bm in frames if f >= fuller]
    step = max(1, len(chosen) // MAX_FUSED_EVALUATED)
    chosen = chosen[::step][:MAX_FUSED_EVALUATED]
    d_static, d_ground = [], []
    for bm in chosen:
        msg = bm.message()
        arr = pc2.read_points(msg).reshape(-1)
        header_ns = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
        times = pc2.point_stamps_ns(msg, arr)
        T_ml = truth.T_map([header_ns + off], "lidar")[0]
        xyz_map = _xyz(arr) @ T_ml[:3, :3].T + T_ml[:3, 3]
        label = np.full(len(arr), -1, np.int64)
        for age in np.unique(arr["age"]):
            sel = np.flatnonzero(arr["age"] == age)
            t_true = None if times.stamps_ns is None else times.stamps_ns[sel] + off
            k = match_scan(truth, t_true, len(sel), header_ns + off)
            if k is not None:
                label[sel] = truth.scan(k).label
        keep = np.arange(len(arr)) % FUSED_POINT_STRIDE == 0
        keep &= np.isfinite(xyz_map).all(axis=1) & (label >= 0)
        q = o3d.core.Tensor(xyz_map[keep].astype(np.float32))
        dist = scene.compute_distance(q).numpy().astype(np.float64)
        lab = label[keep]
        d_static.append(dist[lab == LABEL_STATIC])
        d_ground.append(dist[lab == LABEL_GROUND])
    return {"fusion.static_rmse_m": _rms(d_static), "fusion.static_p95_m": _p95(d_static),
            "fusion.static_rmse_ground_m": _rms(d_ground),
            "fusion.frames_median": float(np.median([f for f, _ in frames])),
            "fusion.clouds_evaluated": len(chosen)}
