"""PointCloud2 decode / encode throughput for a 130,000-point Velodyne-layout cloud.

The layout is the ROS velodyne driver's: x y z intensity float32, ring uint16, time
float32, point_step 22 (unaligned), 2.86 MB of point data. Figures (MB/s of point
data, best and median of ``--repeat`` runs):

- decode: ``msgs.deserialize`` of the CDR bytes, ``read_points`` (the zero-copy
  structured view; target >= 1 GB/s), ``read_xyz`` (float64 (N, 3) + finite mask),
  and the full path CDR -> xyz;
- encode: ``create_cloud_from_array`` (target >= 300 MB/s together with
  serialisation), ``msgs.serialize``, and the full path array -> CDR bytes.

Writes bench/results/pointcloud2.json. Run: ``python -m bench.bench_pointcloud2``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

TARGET_DECODE_MB_S = 1000.0
TARGET_ENCODE_MB_S = 300.0


def velodyne_array(n: int, seed: int = 0) -> np.ndarray:
    """A VLP-16-like sweep in the velodyne driver layout (point_step 22)."""
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                      "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    rng = np.random.default_rng(seed)
    az = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.arange(n) % 16
    elev = np.radians(-15.0 + 2.0 * ring)
    rng_m = rng.uniform(1.0, 60.0, n)
    arr = np.zeros(n, dtype)
    arr["x"] = rng_m * np.cos(elev) * np.cos(az)
    arr["y"] = rng_m * np.cos(elev) * np.sin(az)
    arr["z"] = rng_m * np.sin(elev)
    arr["intensity"] = rng.uniform(0, 255, n)
    arr["ring"] = ring
    arr["time"] = -0.1 + 0.1 * np.arange(n) / n
    return arr


def _time(fn, repeat: int) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.min(times)), float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    """Time decode / encode; print a table, write JSON."""
    from lidar_registration import msgs
    from lidar_registration.msgs import pointcloud2 as pc

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=130_000)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"
                                         / "pointcloud2.json"))
    args = ap.parse_args(argv)

    arr = velodyne_array(args.points)
    header = msgs.make_header(1_700_000_000_000_000_000, "velodyne")
    cloud = pc.create_cloud_from_array(header, arr)
    cdr = msgs.serialize(cloud)
    received = msgs.deserialize(cdr, "sensor_msgs/msg/PointCloud2")
    mb = arr.nbytes / 1e6
    # sanity: the view is zero-copy and what we time is right
    view = pc.read_points(received)
    if not np.shares_memory(view, received.data) or view.tobytes() != arr.tobytes():
        raise RuntimeError("read_points is not a faithful zero-copy view")

    cases = {
        "decode.deserialize": lambda: msgs.deserialize(cdr, "sensor_msgs/msg/PointCloud2"),
        "decode.read_points_view": lambda: pc.read_points(received),
        "decode.read_xyz": lambda: pc.read_xyz(received),
        "decode.cdr_to_xyz": lambda: pc.read_xyz(
            msgs.deserialize(cdr, "sensor_msgs/msg/PointCloud2")),
        "encode.create_cloud_from_array": lambda: pc.create_cloud_from_array(header, arr),
        "encode.serialize": lambda: msgs.serialize(cloud),
        "encode.array_to_cdr": lambda: msgs.serialize(pc.create_cloud_from_array(header, arr)),
    }
    results: dict[str, dict[str, float]] = {}
    for name, fn in cases.items():
        fn()  # warm up
        best, median = _time(fn, args.repeat)
        results[name] = {"best_ms": best * 1e3, "median_ms": median * 1e3,
                         "mb_per_s_best": mb / best, "mb_per_s_median": mb / median}
    decode = results["decode.read_points_view"]["mb_per_s_median"]
    encode = results["encode.array_to_cdr"]["mb_per_s_median"]
    out = {
        "points": args.points, "point_step": 22, "data_mb": mb, "cdr_bytes": len(cdr),
        "repeat": args.repeat, "results": results,
        "targets": {"decode_view_mb_per_s": TARGET_DECODE_MB_S,
                    "encode_mb_per_s": TARGET_ENCODE_MB_S,
                    "decode_view_met": decode >= TARGET_DECODE_MB_S,
                    "encode_met": encode >= TARGET_ENCODE_MB_S},
    }
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"PointCloud2, {args.points} points x 22 B = {mb:.2f} MB (CDR {len(cdr)} B)")
    print(f"{'case':<32} {'best ms':>9} {'median ms':>10} {'MB/s (median)':>14}")
    for name, r in results.items():
        print(f"{name:<32} {r['best_ms']:>9.3f} {r['median_ms']:>10.3f} "
              f"{r['mb_per_s_median']:>14.0f}")
    print(f"decode (zero-copy view) {decode:.0f} MB/s (target {TARGET_DECODE_MB_S:.0f}); "
          f"encode (array -> CDR) {encode:.0f} MB/s (target {TARGET_ENCODE_MB_S:.0f})")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
