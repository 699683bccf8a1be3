"""``lidar-registration simulate``: a synthetic drive (MCAP bag + ground truth)."""

from __future__ import annotations

import argparse


def _outage(text: str):
    try:
        start, dur = (float(v) for v in text.split(":"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected START:DURATION (seconds), got {text!r}"
                                         ) from exc
    if dur <= 0 or start < 0:
        raise argparse.ArgumentTypeError("outage start must be >= 0 and duration > 0")
    return start, dur


def _floats(n_min: int, n_max: int):
    def parse(text: str):
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers: {text!r}"
                                             ) from exc
        if not n_min <= len(vals) <= n_max:
            raise argparse.ArgumentTypeError(f"expected {n_min}..{n_max} numbers: {text!r}")
        return vals
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options (see docs/SIMULATOR.md)."""
    from lidar_registration.sim.config import GNSS_GRADES, IMU_GRADES, SCENARIOS, SENSORS

    parser.add_argument("--scenario", choices=SCENARIOS, default="urban")
    parser.add_argument("--sensor", choices=SENSORS, default="vlp16")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--world-seed", type=int, default=None,
                        help="layout seed (default: --seed); same value -> same world")
    parser.add_argument("--out", required=True, help="output folder (rosbag2 + truth/)")
    parser.add_argument("--origin", type=_floats(3, 3), default=None,
                        help="WGS84 origin of the local ENU map: LAT,LON,H")
    parser.add_argument("--imu-grade", choices=IMU_GRADES, default="tactical")
    parser.add_argument("--gnss-grade", choices=GNSS_GRADES, default="rtk")
    parser.add_argument("--gnss-outage", type=_outage, action="append", default=[],
                        metavar="START:DURATION", help="extra outage (repeatable)")
    parser.add_argument("--gnss-outage-mode", choices=("nofix", "silent"), default="nofix",
                        help="during outages publish NO_FIX messages (NaN) or nothing")
    parser.add_argument("--no-gnss", action="store_true")
    parser.add_argument("--no-gnss-vel", action="store_true", help="omit /gnss/vel")
    parser.add_argument("--gnss-frame-offset", type=_floats(3, 4), default=None,
                        metavar="DE,DN,DU[,DYAW_DEG]",
                        help="known rigid offset of the GNSS-reported frame (second pass)")
    parser.add_argument("--stationary", action="store_true")
    parser.add_argument("--stationary-start", type=float, default=1.0,
                        help="seconds standing still at the start")
    parser.add_argument("--stops", type=int, default=0,
                        help="urban: 1-3 calibration stops with targets at other headings")
    parser.add_argument("--stop-duration", type=float, default=3.0, help="seconds per stop")
    parser.add_argument("--speed", type=float, default=None, help="cruise speed m/s")
    parser.add_argument("--lane-offset", type=float, default=0.0,
                        help="lateral shift of the driven line (m, left positive)")
    parser.add_argument("--start-offset", type=float, default=0.0,
                        help="start this many metres further along the route")
    parser.add_argument("--initial-speed", type=float, default=0.0,
                        help="speed at t=0 (m/s; needs --stationary-start 0)")
    parser.add_argument("--lidar-rate", type=float, default=None, help="Hz")
    parser.add_argument("--horizontal-resolution", type=float, default=None,
                        help="vlp16/hdl64 column spacing (deg)")
    parser.add_argument("--layout", choices=("velodyne", "ouster"), default="velodyne")
    parser.add_argument("--full-truth", action="store_true", help="store hit_enu per point")
    parser.add_argument("--passes", type=int, default=1,
                        help="2: also write OUT/pass2, same world, --pass-offset applied")
    parser.add_argument("--pass-offset", type=_floats(3, 4), default=(0.5, -0.3, 0.1, 0.2),
                        metavar="DE,DN,DU[,DYAW_DEG]",
                        help="GNSS frame offset of pass 2 (default 0.5,-0.3,0.1,0.2)")
    parser.add_argument("--threads", type=int, default=1, help="ray-casting threads")


def config_from_args(args):
    """SimConfig from parsed arguments."""
    from lidar_registration.sim.config import SimConfig

    kw = dict(scenario=args.scenario, sensor=args.sensor, duration_s=args.duration,
              seed=args.seed, world_seed=args.world_seed, imu_grade=args.imu_grade,
              gnss_grade=args.gnss_grade, gnss_outages=tuple(args.gnss_outage),
              gnss_outage_mode=args.gnss_outage_mode, no_gnss=args.no_gnss,
              gnss_vel=not args.no_gnss_vel, stationary=args.stationary,
              stationary_start_s=args.stationary_start, stops=args.stops,
              stop_duration_s=args.stop_duration, speed_mps=args.speed,
              lane_offset_m=args.lane_offset, start_offset_m=args.start_offset,
              initial_speed_mps=args.initial_speed, lidar_rate_hz=args.lidar_rate,
              horizontal_resolution_deg=args.horizontal_resolution, layout=args.layout,
              full_truth=args.full_truth, raycast_threads=args.threads)
    if args.origin is not None:
        kw["origin"] = tuple(args.origin)
    if args.gnss_frame_offset is not None:
        kw["gnss_frame_offset"] = tuple(args.gnss_frame_offset) + (0.0,) * (
            4 - len(args.gnss_frame_offset))
    return SimConfig(**kw)


def run(args) -> int:
    """Simulate and write; returns 0 on success, 2 on a bad configuration."""
    import logging
    import time
    from pathlib import Path

    from lidar_registration.sim import simulate_drive, write_drive

    log = logging.getLogger("lidar_registration.simulate")
    try:
        config = config_from_args(args)
    except ValueError as exc:
        log.error("bad configuration: %s", exc)
        return 2
    configs = [(Path(args.out), config)]
    if args.passes == 2:
        off = tuple(args.pass_offset) + (0.0,) * (4 - len(args.pass_offset))
        configs.append((Path(args.out) / "pass2", config.replace(
            seed=config.seed + 1, world_seed=config.effective_world_seed,
            gnss_frame_offset=off, lane_offset_m=config.lane_offset_m + 1.0)))
    elif args.passes != 1:
        log.error("--passes must be 1 or 2")
        return 2
    for out, cfg in configs:
        t0 = time.perf_counter()
        drive = simulate_drive(cfg)
        files = write_drive(drive, out)
        n_pts = sum(len(s.true_range_m) for s in drive.scans)
        print(f"simulated {cfg.scenario}/{cfg.sensor} {cfg.duration_s:.1f} s seed {cfg.seed}: "
              f"{len(drive.scans)} scans, {n_pts} points, "
              f"{len(drive.gnss_outages_s)} GNSS outage(s) -> {files.get('bag')} "
              f"({time.perf_counter() - t0:.1f} s)")
    return 0
