"""Trajectory products of the georeference node: ``trajectory.tum`` and ``trajectory.csv``.

Both start with ``#`` header lines naming the map frame (kind, WGS84 datum, EPSG for
UTM) so the coordinates can be reprojected; :func:`read_trajectory_tum` parses them back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration.geodesy import LocalFrame

__all__ = ["read_trajectory_sigmas", "read_trajectory_tum", "write_trajectory_products"]


def write_trajectory_products(output_dir: Path, frame: LocalFrame, stamps_ns: np.ndarray,
                              positions: np.ndarray, R_map_base: np.ndarray,
                              sigmas: np.ndarray, source: str) -> dict[str, str]:
    """Write the TUM and CSV files; returns ``{product: file name}``.

    ``sigmas`` (N, 6): east, north, up [m] and attitude errors about east, north, up [rad].
    The CSV has WGS84 latitude / longitude / ellipsoidal height, roll / pitch / yaw (deg,
    ZYX of ``R_map_base``; yaw from east, counter-clockwise) and the 1-sigma values.
    """
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    stamps_ns = np.asarray(stamps_ns, np.int64)
    q = Rotation.from_matrix(R_map_base).as_quat()
    t_s = stamps_ns // 1_000_000_000 + (stamps_ns % 1_000_000_000) * 1e-9
    head = [f"# map_frame: {frame.header_line()}", f"# trajectory: T_map_base, {source}"]
    tum = output_dir / "trajectory.tum"
    with tum.open("w") as fh:
        fh.write("\n".join(head) + "\n# t_s x y z qx qy qz qw\n")
        data = np.column_stack([t_s, positions, q])
        np.savetxt(fh, data, fmt=["%.9f"] + ["%.6f"] * 3 + ["%.9f"] * 4)
    lat, lon, h = frame.from_map(positions)
    rpy = Rotation.from_matrix(R_map_base).as_euler("ZYX", degrees=True)[:, ::-1]
    sig = np.asarray(sigmas, float)
    csv = output_dir / "trajectory.csv"
    cols = ("stamp_ns,lat_deg,lon_deg,height_m,roll_deg,pitch_deg,yaw_deg,sigma_east_m,"
            "sigma_north_m,sigma_up_m,sigma_roll_deg,sigma_pitch_deg,sigma_yaw_deg")
    # rows from Python numbers (the same values and formats as numpy's scalars, ~3x faster)
    cols_val = zip(stamps_ns.tolist(), np.asarray(lat, float).reshape(-1).tolist(),
                   np.asarray(lon, float).reshape(-1).tolist(),
                   np.asarray(h, float).reshape(-1).tolist(), rpy.tolist(),
                   sig[:, :3].tolist(), np.degrees(sig[:, 3:6]).tolist())
    with csv.open("w") as fh:
        fh.write("\n".join(head) + "\n" + cols + "\n")
        fh.write("".join(
            f"{t},{la:.10f},{lo:.10f},{hh:.4f},{r[0]:.5f},{r[1]:.5f},{r[2]:.5f},"
            f"{sp[0]:.4f},{sp[1]:.4f},{sp[2]:.4f},{sa[0]:.5f},{sa[1]:.5f},{sa[2]:.5f}\n"
            for t, la, lo, hh, r, sp, sa in cols_val))
    return {"trajectory_tum": tum.name, "trajectory_csv": csv.name}


def read_trajectory_tum(path: Path) -> tuple[LocalFrame | None, np.ndarray, np.ndarray]:
    """``(frame or None, stamps_ns (N,), T_map_base (N, 4, 4))`` from a trajectory.tum."""
    frame = None
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.startswith("# map_frame:"):
            frame = LocalFrame.parse_header_line(line.split(":", 1)[1])
        elif line and not line.startswith("#"):
            rows.append(line.split())
    if not rows:
        return frame, np.zeros(0, np.int64), np.zeros((0, 4, 4))
    sec_str = [r[0] for r in rows]
    stamps = np.array([int(s.split(".")[0]) * 1_000_000_000 +
                       int((s.split(".") + ["0"])[1].ljust(9, "0")[:9]) for s in sec_str],
                      np.int64)
    vals = np.array([[float(x) for x in r[1:8]] for r in rows])
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(vals[:, 3:7]).as_matrix()
    T[:, :3, 3] = vals[:, :3]
    return frame, stamps, T


def read_trajectory_sigmas(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps_ns (N,), sigmas (N, 6))`` from a trajectory.csv: east, north, up [m] and
    the attitude about east, north, up [deg] (the CSV's roll / pitch / yaw sigma columns)."""
    stamps, sig = [], []
    for line in Path(path).read_text().splitlines():
        if not line or line.startswith("#") or line.startswith("stamp_ns"):
            continue
        f = line.split(",")
        stamps.append(int(f[0]))
        sig.append([float(v) for v in f[7:13]])
    return np.asarray(stamps, np.int64), np.asarray(sig, float).reshape(-1, 6)
