"""Georeferencing and trajectory metrics against the simulator truth.

- ``georef.rmse_m.{east,north,up}``: georeferenced point minus the true (noise-free) hit
  point, over all valid points of all ``/points/georeferenced`` clouds. Pairing: the
  cloud's header stamp names its truth scan (same point order and count); the pairing is
  confirmed per point through the ``point_stamps_ns`` times plus the true clock offset.
  Scans that cannot be paired are counted (``georef.unpaired_scans``), not guessed.
- ``trajectory.ate_rmse_m``: the run's trajectory product (``trajectory.tum``: the published
  odometry, or the RTS-smoothed trajectory in offline mode) against the true base_link
  poses at the same (true-clock) stamps, no alignment (absolute georeferencing);
  ``trajectory.online.*`` the same for the ``/odometry/georeferenced`` messages.
- ``trajectory.heading_rmse_deg``: yaw of ``R_est R_true^T``.

When the run's map frame (read from ``trajectory.tum``'s header) differs from the truth's
ENU datum, the run's coordinates are re-expressed in the truth frame via WGS84.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["compute"]

log = logging.getLogger(__name__)

POINTS_TOPIC = "/points/georeferenced"
ODOM_TOPIC = "/odometry/georeferenced"


def _frames(run_dir: Path, truth: Any):
    from lidar_registration.geodesy import Datum, LocalFrame
    from lidar_registration.georeference_products import read_trajectory_tum

    o = truth.origin
    truth_frame = LocalFrame(Datum(float(o["lat_deg"]), float(o["lon_deg"]), float(o["h_m"])))
    run_frame = None
    tum = run_dir / "trajectory.tum"
    if tum.exists():
        run_frame, _, _ = read_trajectory_tum(tum)
    return run_frame, truth_frame


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def compute(run_dir: str | Path, truth: Any) -> dict[str, Any]:
    """Metrics of one run (``run_dir/output.mcap``) against ``truth`` (a loaded Truth)."""
    from lidar_registration.io.bags import BagReader
    from lidar_registration.msgs import pointcloud2 as pc2
    from lidar_registration.msgs import stamp_to_ns

    run_dir = Path(run_dir)
    reader = BagReader(run_dir / "output.mcap")
    run_frame, truth_frame = _frames(run_dir, truth)
    convert = run_frame is not None and run_frame != truth_frame
    off = truth.lidar_clock_offset_ns
    out: dict[str, Any] = {}

    res, in_out = [], []
    n_scans = unpaired = n_nan = n_total = 0
    for bm in reader.messages(topics=[POINTS_TOPIC]):
        cloud = bm.message()
        arr = pc2.read_points(cloud)
        st = truth.scan_by_stamp(stamp_to_ns(cloud.header.stamp))
        if st is None or len(st) != len(arr):
            unpaired += 1
            continue
        times = pc2.point_stamps_ns(cloud, arr)
        if times.stamps_ns is not None:
            dt = np.abs(times.stamps_ns + off - st.point_stamps_ns)
            if np.median(dt) > 10_000:  # > 10 us: not the same points
                unpaired += 1
                continue
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        ok = np.isfinite(xyz).all(axis=1)
        n_total += len(xyz)
        n_nan += int((~ok).sum())
        p = xyz[ok]
        if convert and len(p):
            p = run_frame.convert_to(truth_frame, p)
        res.append(p - st.hit_enu[ok])
        in_out.append(truth.in_outage(st.point_stamps_ns[ok]))
        n_scans += 1
    if res:
        r = np.concatenate(res)
        o = np.concatenate(in_out)
        for i, axis in enumerate(("east", "north", "up")):
            out[f"georef.rmse_m.{axis}"] = _rms(r[:, i])
            out[f"georef.mean_m.{axis}"] = float(r[:, i].mean())
            if (~o).any():
                out[f"georef.rmse_m_outside_outage.{axis}"] = _rms(r[~o, i])
            if o.any():
                out[f"georef.rmse_m_in_outage.{axis}"] = _rms(r[o, i])
        d3 = np.linalg.norm(r, axis=1)
        out["georef.rmse_3d_m"] = _rms(d3)
        out["georef.p95_3d_m"] = float(np.percentile(d3, 95))
    out["georef.scans"] = n_scans
    out["georef.unpaired_scans"] = unpaired
    out["georef.points"] = n_total
    out["georef.nan_points"] = n_nan

    stamps, pos, quat = [], [], []
    for bm in reader.messages(topics=[ODOM_TOPIC]):
        m = bm.message()
        stamps.append(stamp_to_ns(m.header.stamp))
        pp, q = m.pose.pose.position, m.pose.pose.orientation
        pos.append([pp.x, pp.y, pp.z])
        quat.append([q.x, q.y, q.z, q.w])
    online = _trajectory_metrics(truth, np.asarray(stamps, np.int64), np.asarray(pos),
                                 np.asarray(quat), run_frame if convert else None, truth_frame)
    out.update({k.replace("trajectory.", "trajectory.online."): v for k, v in online.items()})
    tum = run_dir / "trajectory.tum"
    if tum.exists():
        from lidar_registration.georeference_products import read_trajectory_tum

        _, s, T = read_trajectory_tum(tum)
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(s) else np.zeros((0, 4))
        out.update(_trajectory_metrics(truth, s, T[:, :3, 3], q,
                                       run_frame if convert else None, truth_frame))
    else:
        out.update(online)
    return out


def _trajectory_metrics(truth: Any, s: np.ndarray, p: np.ndarray, q: np.ndarray,
                        run_frame: Any, truth_frame: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if not len(s):
        return out
    ts = truth.poses_stamps_ns
    keep = (s >= ts[0]) & (s <= ts[-1])
    s, p, q = s[keep], p[keep], q[keep]
    if not len(s):
        return out
    if run_frame is not None:
        p = run_frame.convert_to(truth_frame, p)
    R_true, t_true = truth.pose_at(s, "base")
    d = p - t_true
    out["trajectory.ate_rmse_m"] = _rms(np.linalg.norm(d, axis=1))
    for i, axis in enumerate(("east", "north", "up")):
        out[f"trajectory.rmse_m.{axis}"] = _rms(d[:, i])
    err = Rotation.from_quat(q) * R_true.inv()
    out["trajectory.heading_rmse_deg"] = _rms(np.degrees(err.as_euler("ZYX")[:, 0]))
    out["trajectory.attitude_rmse_deg"] = _rms(np.degrees(np.linalg.norm(err.as_rotvec(),
                                                                         axis=1)))
    out["trajectory.samples"] = int(len(s))
    o = truth.in_outage(s)
    if o.any():
        e = np.linalg.norm(d[o], axis=1)
        out["trajectory.ate_rmse_m_in_outage"] = _rms(e)
        out["trajectory.max_error_m_in_outage"] = float(e.max())
        # error-vs-outage-time curve of the longest outage: position error k s into it
        err = np.linalg.norm(d, axis=1)
        a, b = max(truth.gnss_outages_ns, key=lambda ab: ab[1] - ab[0])
        out["trajectory.longest_outage_s"] = (b - a) * 1e-9
        for k in range(0, int((b - a) * 1e-9) + 1):
            j = int(np.searchsorted(s, a + k * 1_000_000_000))
            if 0 <= j < len(s) and abs(int(s[j]) - (a + k * 1_000_000_000)) < 100_000_000:
                out[f"trajectory.outage_error_m.at_{k:02d}s"] = float(err[j])
    return out
