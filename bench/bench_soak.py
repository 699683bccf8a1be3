"""Soak benchmark: 20 Hz x 130,000-point clouds through georeference -> map_building.

The library path on the replay backend (in-process, as ``process`` runs it): a synthetic
vehicle drives laps of a 50 m-radius circle at 10 m/s through a static world (ground,
two ring walls, poles) so the map saturates after the first lap; IMU 200 Hz, GNSS fix and
velocity 10 Hz, clouds 20 Hz of 130,000 points (Velodyne layout, per-point times over
the 50 ms sweep), generated from the world at the vehicle pose. Every few seconds of wall
time it samples RSS (``/proc/self/status`` VmRSS), open file descriptors
(``/proc/self/fd``), the nodes' queues (georeference ``waiting``, map_building
``pending``: the backlog), the map size, and the per-cloud latency (callback time).

    python -m bench.bench_soak [--minutes 10] [--max-wall-minutes N] [--points 130000]

``--minutes`` is data time; the run stops early at ``--max-wall-minutes`` (reported).
Writes ``bench/results/soak.json`` (with the RSS curve) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
G0 = 9.80665
RADIUS_M, SPEED_MPS = 50.0, 10.0  # RADIUS_M: --radius
LAT0, LON0, H0 = 48.1351, 11.5820, 520.0


def proc_status(pid: int | str = "self") -> tuple[float, int]:
    """(RSS MB, open fds) of a process from /proc; NaN / -1 once it is gone."""
    try:
        rss = next(int(line.split()[1]) / 1024.0
                   for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if line.startswith("VmRSS:"))
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration):
        return float("nan"), -1


def rss_mb() -> float:
    return proc_status()[0]


def open_fds() -> int:
    return proc_status()[1]


class World:
    """Static points (ENU, origin at the circle centre) and the vehicle on the circle."""

    def __init__(self, seed: int = 5) -> None:
        rng = np.random.default_rng(seed)
        n_g = 400_000
        r = np.sqrt(rng.uniform(0, (RADIUS_M + 40.0) ** 2, n_g))
        a = rng.uniform(0, 2 * np.pi, n_g)
        ground = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(0, 0.01, n_g)]
        walls = []
        for rad in (max(RADIUS_M - 12.0, 5.0), RADIUS_M + 12.0):
            n_w = 300_000
            a = rng.uniform(0, 2 * np.pi, n_w)
            walls.append(np.c_[rad * np.cos(a), rad * np.sin(a), rng.uniform(0, 6, n_w)])
        poles = []
        for k in range(40):
            ang = 2 * np.pi * k / 40
            c = np.array([(RADIUS_M + 6.0) * np.cos(ang), (RADIUS_M + 6.0) * np.sin(ang)])
            a = rng.uniform(0, 2 * np.pi, 3000)
            poles.append(np.c_[c[0] + 0.2 * np.cos(a), c[1] + 0.2 * np.sin(a),
                               rng.uniform(0, 4, 3000)])
        self.points = np.vstack([ground, *walls, *poles])
        self.rng = rng

    @staticmethod
    def pose(t_s: float) -> tuple[np.ndarray, float]:
        """Position (ENU) and yaw of base_link at t (counter-clockwise laps)."""
        w = SPEED_MPS / RADIUS_M
        th = w * t_s
        p = np.array([RADIUS_M * math.cos(th), RADIUS_M * math.sin(th), 1.0])
        return p, th + math.pi / 2

    def cloud_lidar(self, t_s: float, n: int) -> np.ndarray:
        p, yaw = self.pose(t_s)
        d = self.points[:, :2] - p[:2]
        near = np.flatnonzero(np.einsum("ij,ij->i", d, d) < 70.0 ** 2)
        pick = near[self.rng.integers(0, len(near), n)]
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pts = (self.points[pick] - p) @ R  # map -> base_link (= lidar: identity mounting)
        return pts + self.rng.normal(0, 0.01, pts.shape)


class Stream:
    """The soak's sensor messages at data time ``t_s`` (stamps ``T0 + t_s``): IMU (no
    orientation), GNSS fix (RTK sigma) and velocity, wheel odometry, the LiDAR cloud."""

    DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                      "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})

    def __init__(self, world: World, T0_ns: int, points: int = 130_000,
                 sweep_s: float = 0.05) -> None:
        from lidar_registration.geodesy import Datum, LocalFrame

        self.world, self.T0_ns = world, T0_ns
        self.frame = LocalFrame(Datum(LAT0, LON0, H0))
        self.w = SPEED_MPS / RADIUS_M
        self.arr = np.zeros(points, self.DTYPE)
        self.arr["ring"] = np.arange(points) % 16
        self.arr["intensity"] = 50.0
        self.arr["time"] = np.linspace(0.0, sweep_s, points, endpoint=False)

    def _header(self, t_s: float, frame_id: str):
        from lidar_registration import msgs

        return msgs.make_header(self.T0_ns + round(t_s * 1e9), frame_id)

    def imu(self, t_s: float):
        from lidar_registration import msgs

        no = np.zeros(9)
        no[0] = -1.0
        return msgs.Imu(header=self._header(t_s, "base_link"),
                        orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                        orientation_covariance=no,
                        angular_velocity=msgs.Vector3(x=0.0, y=0.0, z=self.w),
                        angular_velocity_covariance=np.zeros(9),
                        linear_acceleration=msgs.Vector3(x=0.0, y=SPEED_MPS * self.w, z=G0),
                        linear_acceleration_covariance=np.zeros(9))

    def fix(self, t_s: float):
        from lidar_registration import msgs

        p, _ = self.world.pose(t_s)
        lat, lon, h = self.frame.from_map(p[None])
        Status = msgs.get_type("sensor_msgs/msg/NavSatStatus")
        return msgs.NavSatFix(header=self._header(t_s, "gnss"),
                              status=Status(status=2, service=1), latitude=float(lat[0]),
                              longitude=float(lon[0]), altitude=float(h[0]),
                              position_covariance=np.diag([0.02 ** 2] * 3).reshape(9),
                              position_covariance_type=2)

    def vel(self, t_s: float):
        from lidar_registration import msgs

        _, yaw = self.world.pose(t_s)
        twist = msgs.get_type("geometry_msgs/msg/Twist")(
            linear=msgs.Vector3(x=SPEED_MPS * math.cos(yaw), y=SPEED_MPS * math.sin(yaw),
                                z=0.0),
            angular=msgs.Vector3(x=0.0, y=0.0, z=0.0))
        return msgs.get_type("geometry_msgs/msg/TwistWithCovarianceStamped")(
            header=self._header(t_s, "gnss"),
            twist=msgs.get_type("geometry_msgs/msg/TwistWithCovariance")(
                twist=twist, covariance=np.diag([0.05 ** 2] * 3 + [1.0] * 3).reshape(36)))

    def odom(self, t_s: float):
        """Wheel odometry in ``odom`` (= the circle's frame here): pose and body twist."""
        from scipy.spatial.transform import Rotation

        from lidar_registration.msgs.convert import make_odometry

        p, yaw = self.world.pose(t_s)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
        T[:3, 3] = p
        return make_odometry(T, self.T0_ns + round(t_s * 1e9), "odom", "base_link",
                             pose_cov6=np.diag([0.01] * 6), twist_linear=[SPEED_MPS, 0, 0],
                             twist_angular=[0, 0, self.w],
                             twist_cov6=np.diag([0.01 ** 2] * 6))

    def cloud(self, t_s: float):
        """The 130,000-point cloud of the sweep starting at ``t_s`` (lidar = base_link)."""
        from lidar_registration.msgs import pointcloud2 as pc2

        pts = self.world.cloud_lidar(t_s, len(self.arr))
        self.arr["x"], self.arr["y"], self.arr["z"] = pts.T
        return pc2.create_cloud_from_array(self._header(t_s, "lidar"), self.arr)


def main(argv: list[str] | None = None) -> int:
    global RADIUS_M
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="data time to replay")
    ap.add_argument("--max-wall-minutes", type=float, default=None,
                    help="stop early after this much wall time (reported)")
    ap.add_argument("--points", type=int, default=130_000)
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--sample-s", type=float, default=5.0, help="wall seconds per sample")
    ap.add_argument("--radius", type=float, default=50.0,
                    help="lap radius (m): smaller laps revisit the map sooner")
    ap.add_argument("--out", default=str(RESULTS / "soak.json"))
    args = ap.parse_args(argv)
    RADIUS_M = args.radius
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("lidar_registration").setLevel(logging.ERROR)

    from lidar_registration.nodes import node_class
    from lidar_registration.runtime.replay import ReplayContext

    world = World()
    ctx = ReplayContext()
    geo = node_class("georeference")(context=ctx, parameter_overrides={
        "use_sim_time": True, "offline_smoothing": False})
    mapper = node_class("map_building")(context=ctx, parameter_overrides={
        "use_sim_time": True})
    sweep = 1.0 / args.rate_hz
    T0 = 1_700_000_000_000_000_000
    imu_dt, fix_dt, cloud_dt = 0.005, 0.1, sweep
    stream = Stream(world, T0, args.points, sweep)
    imu, fix, vel = stream.imu, stream.fix, stream.vel

    duration_s = args.minutes * 60.0
    wall_limit = args.max_wall_minutes * 60.0 if args.max_wall_minutes else math.inf
    samples = []
    t_imu = t_fix = 0.0
    t_cloud = cloud_dt
    wall0 = time.perf_counter()
    next_sample = 0.0
    n_clouds = 0
    gen_s = 0.0
    stopped_early = False
    rss0 = rss_mb()
    fds0 = open_fds()

    def sample(t_s):
        acc_g = geo.inputs.as_dict().get("points", {})
        acc_m = mapper.inputs.as_dict().get("points/georeferenced", {})
        samples.append({
            "wall_s": round(time.perf_counter() - wall0, 2), "data_s": round(t_s, 2),
            "rss_mb": round(rss_mb(), 1), "open_fds": open_fds(), "clouds_in": n_clouds,
            "georef_used": acc_g.get("used", 0), "georef_rejected": acc_g.get("rejected", 0),
            "georef_waiting": len(geo.waiting), "map_used": acc_m.get("used", 0),
            "map_rejected": acc_m.get("rejected", 0), "map_pending": len(mapper.pending),
            "map_points": int(mapper.mapper.map.n_points),
            "map_voxels": int(mapper.mapper.map.n_voxels),
            "map_mb": round(mapper.mapper.map.nbytes / 1e6, 1),
            "rss_minus_map_mb": round(rss_mb() - mapper.mapper.map.nbytes / 2**20, 1)})

    while t_cloud <= duration_s:
        # deliver everything up to the end of this sweep (+ 3 ms), then the cloud
        t_log = t_cloud + sweep + 0.003
        while min(t_imu, t_fix) <= t_log:
            if t_imu <= t_fix:
                ctx.inject("/imu/data", "sensor_msgs/msg/Imu", imu(t_imu),
                           T0 + round(t_imu * 1e9))
                t_imu += imu_dt
            else:
                tt = T0 + round(t_fix * 1e9) + 20_000_000
                ctx.inject("/gnss/fix", "sensor_msgs/msg/NavSatFix", fix(t_fix), tt)
                ctx.inject("/gnss/vel", "geometry_msgs/msg/TwistWithCovarianceStamped",
                           vel(t_fix), tt)
                t_fix += fix_dt
        g0 = time.perf_counter()
        cloud = stream.cloud(t_cloud)
        gen_s += time.perf_counter() - g0
        ctx.inject("/points", "sensor_msgs/msg/PointCloud2", cloud, T0 + round(t_log * 1e9))
        n_clouds += 1
        t_cloud += cloud_dt
        elapsed = time.perf_counter() - wall0
        if elapsed >= next_sample:
            sample(t_cloud)
            next_sample = elapsed + args.sample_s
            s = samples[-1]
            print(f"  wall {s['wall_s']:7.1f} s  data {s['data_s']:7.1f} s  rss "
                  f"{s['rss_mb']:7.1f} MB (map {s['map_mb']:6.1f})  fds {s['open_fds']:3d}  "
                  f"clouds {n_clouds:6d}  waiting {s['georef_waiting']:2d}/"
                  f"{s['map_pending']:2d}  map {s['map_points']:8d} pts "
                  f"{s['map_voxels']:7d} vox", flush=True)
        if elapsed > wall_limit:
            stopped_early = True
            break
    sample(t_cloud - cloud_dt)
    wall = time.perf_counter() - wall0
    data_s = samples[-1]["data_s"]

    def lat(node, key):
        ts = np.asarray(node.timings.get(key, []), float) * 1e3
        if not len(ts):
            return None
        return {"n": int(len(ts)), "mean_ms": float(ts.mean()),
                "p50_ms": float(np.percentile(ts, 50)), "p95_ms": float(np.percentile(ts, 95)),
                "max_ms": float(ts.max())}

    rss = np.array([s["rss_mb"] for s in samples])
    half = rss[len(rss) // 2:]
    other = np.array([s["rss_minus_map_mb"] for s in samples])
    other_half = other[len(other) // 2:]
    result = {
        "config": {"minutes_requested": args.minutes, "points": args.points,
                   "radius_m": RADIUS_M, "speed_mps": SPEED_MPS,
                   "rate_hz": args.rate_hz, "max_wall_minutes": args.max_wall_minutes,
                   "path": "replay: georeference -> map_building", "stopped_early":
                   stopped_early},
        "data_s": data_s, "wall_s": wall, "clouds": n_clouds,
        "speed_x_realtime": data_s / wall if wall > 0 else None,
        "generation_s": gen_s,
        "rss_mb": {"start": rss0, "end": float(rss[-1]), "max": float(rss.max()),
                   "second_half_growth": float(half.max() - half.min()) if len(half) else 0.0,
                   "minus_map_second_half_growth": float(other_half.max() - other_half.min())
                   if len(other_half) else 0.0},
        "open_fds": {"start": fds0, "end": samples[-1]["open_fds"],
                     "max": max(s["open_fds"] for s in samples)},
        "backlog": {"georef_waiting_max": max(s["georef_waiting"] for s in samples),
                    "map_pending_max": max(s["map_pending"] for s in samples)},
        "accounting": {"georeference": geo.inputs.as_dict(),
                       "map_building": mapper.inputs.as_dict()},
        "latency": {"georeference_points": lat(geo, "points"),
                    "map_building_points": lat(mapper, "points/georeferenced")},
        "map_points_end": samples[-1]["map_points"],
        "samples": samples,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nsoak: {n_clouds} clouds x {args.points} points, {data_s:.1f} s of data in "
          f"{wall:.1f} s wall ({result['speed_x_realtime']:.2f}x real time)"
          + (" [stopped at the wall limit]" if stopped_early else ""))
    print(f"{'metric':34s} {'value':>12s}")
    rows = [("RSS start / end / max (MB)", f"{rss0:.0f}/{rss[-1]:.0f}/{rss.max():.0f}"),
            ("RSS growth, 2nd half (MB)", f"{result['rss_mb']['second_half_growth']:.1f}"),
            ("RSS - map storage, 2nd half growth",
             f"{result['rss_mb']['minus_map_second_half_growth']:.1f}"),
            ("map voxels at end", str(samples[-1]["map_voxels"])),
            ("open fds start / end / max", f"{fds0}/{samples[-1]['open_fds']}/"
             f"{result['open_fds']['max']}"),
            ("georef waiting max", str(result["backlog"]["georef_waiting_max"])),
            ("map pending max", str(result["backlog"]["map_pending_max"])),
            ("map points at end", str(result["map_points_end"]))]
    for name, key in (("georeference ms/cloud p50/p95", "georeference_points"),
                      ("map_building ms/cloud p50/p95", "map_building_points")):
        v = result["latency"][key]
        rows.append((name, f"{v['p50_ms']:.0f}/{v['p95_ms']:.0f}" if v else "-"))
    for name, value in rows:
        print(f"{name:34s} {value:>12s}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
