"""Simulator configuration: the drive, the sensors, their grades and the mounting."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

SCENARIOS = ("urban", "highway", "corridor")
SENSORS = ("vlp16", "hdl64", "4layer")
IMU_GRADES = ("consumer", "tactical", "navigation")
GNSS_GRADES = ("rtk", "dgps", "sps")

#: Drive epoch (true clock, UTC ns) of t = 0: 2024-06-03 10:00:00 UTC.
EPOCH_NS = 1_717_408_800_000_000_000

# IMU error models. Densities: gyro rad/s/sqrt(Hz), accel m/s^2/sqrt(Hz); bias random walk
# rad/s/sqrt(s), m/s^2/sqrt(s); turn-on bias (1 sigma) rad/s, m/s^2.
IMU_GRADE_PARAMS = {
    "consumer": {"gyro_noise": np.radians(0.014), "accel_noise": 150e-6 * 9.80665,
                 "gyro_bias_rw": np.radians(10.0 / 3600.0) / 30.0,
                 "accel_bias_rw": 100e-6 * 9.80665 / 60.0,
                 "gyro_bias0": np.radians(0.3), "accel_bias0": 20e-3 * 9.80665},
    "tactical": {"gyro_noise": np.radians(0.15 / 60.0), "accel_noise": 0.05 / 60.0,
                 "gyro_bias_rw": np.radians(1.0 / 3600.0) / 60.0,
                 "accel_bias_rw": 10e-6 * 9.80665 / 60.0,
                 "gyro_bias0": np.radians(1.0 / 3600.0), "accel_bias0": 1e-3 * 9.80665},
    "navigation": {"gyro_noise": np.radians(0.002 / 60.0), "accel_noise": 0.01 / 60.0,
                   "gyro_bias_rw": np.radians(0.005 / 3600.0) / 60.0,
                   "accel_bias_rw": 1e-6 * 9.80665 / 60.0,
                   "gyro_bias0": np.radians(0.01 / 3600.0), "accel_bias0": 25e-6 * 9.80665},
}

# GNSS error models: horizontal / vertical sigma (m), Gauss-Markov correlation time (s),
# NavSatStatus.status, velocity sigma (m/s), reacquisition time after an outage (s).
GNSS_GRADE_PARAMS = {
    "rtk": {"sigma_h": 0.02, "sigma_v": 0.03, "tau_s": 2.0, "status": 2, "sigma_vel": 0.02,
            "reacquire_s": 1.0},
    "dgps": {"sigma_h": 0.5, "sigma_v": 0.8, "tau_s": 30.0, "status": 1, "sigma_vel": 0.05,
             "reacquire_s": 0.5},
    "sps": {"sigma_h": 1.5, "sigma_v": 2.5, "tau_s": 60.0, "status": 0, "sigma_vel": 0.1,
            "reacquire_s": 0.5},
}


@dataclass(frozen=True)
class Calibration:
    """Mounting in the DEVELOPING.md calibration format (base_link = IMU frame)."""

    lever_arm_m: tuple = (0.42, -0.18, 1.35)
    boresight_rpy_deg: tuple = (0.35, -0.25, 0.45)
    gnss_lever_arm_m: tuple = (-0.35, 0.12, 1.25)
    lidar_clock_offset_s: float = 0.0042
    odom_scale: float = 1.015

    def as_dict(self) -> dict:
        """The YAML mapping (lists, floats)."""
        return {"lever_arm_m": [float(v) for v in self.lever_arm_m],
                "boresight_rpy_deg": [float(v) for v in self.boresight_rpy_deg],
                "gnss_lever_arm_m": [float(v) for v in self.gnss_lever_arm_m],
                "lidar_clock_offset_s": float(self.lidar_clock_offset_s),
                "odom_scale": float(self.odom_scale)}


#: What a user would start from: a few cm / ~0.4 deg off, no clock offset, no odometer scale.
NOMINAL_CALIBRATION = Calibration(lever_arm_m=(0.40, -0.15, 1.30),
                                  boresight_rpy_deg=(0.0, 0.0, 0.0),
                                  gnss_lever_arm_m=(-0.30, 0.10, 1.20),
                                  lidar_clock_offset_s=0.0, odom_scale=1.0)


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a drive. Same config + seed -> identical output."""

    scenario: str = "urban"
    sensor: str = "vlp16"
    duration_s: float = 10.0
    seed: int = 1
    world_seed: int | None = None          # None: = seed (same world_seed -> same world)
    origin: tuple = (48.1351, 11.5820, 520.0)  # lat_deg, lon_deg, h_m (Munich)
    imu_grade: str = "tactical"
    gnss_grade: str = "rtk"
    gnss_outages: tuple = ()               # ((start_s, duration_s), ...) on top of the scene's
    no_gnss: bool = False
    gnss_vel: bool = True
    gnss_outage_mode: str = "nofix"        # "nofix": NO_FIX messages (NaN position); "silent"
    gnss_frame_offset: tuple = (0.0, 0.0, 0.0, 0.0)  # dE, dN, dU (m), dyaw (deg) of GNSS frame
    stationary: bool = False
    stationary_start_s: float = 1.0        # vehicle stands still first (IMU alignment, targets)
    stops: int = 0                         # urban: calibration stops (targets, other headings)
    stop_duration_s: float = 3.0
    speed_mps: float | None = None         # cruise speed; None: scenario default
    lane_offset_m: float = 0.0             # lateral shift of the driven line (left positive)
    initial_speed_mps: float = 0.0         # speed at t = 0 (only with stationary_start_s = 0)
    start_offset_m: float = 0.0            # start this far further along the route
    lidar_rate_hz: float | None = None     # None: sensor default
    horizontal_resolution_deg: float | None = None  # vlp16/hdl64 column spacing
    layout: str = "velodyne"               # velodyne | ouster (t uint32 ns)
    full_truth: bool = False               # also store hit_enu in points_truth.npz
    imu_rate_hz: float = 200.0
    gnss_rate_hz: float = 10.0
    odom_rate_hz: float = 50.0
    truth_rate_hz: float = 400.0
    calibration: Calibration = field(default_factory=Calibration)
    nominal_calibration: Calibration = NOMINAL_CALIBRATION
    raycast_threads: int = 1

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {SENSORS}, got {self.sensor!r}")
        if self.imu_grade not in IMU_GRADES:
            raise ValueError(f"imu_grade must be one of {IMU_GRADES}")
        if self.gnss_grade not in GNSS_GRADES:
            raise ValueError(f"gnss_grade must be one of {GNSS_GRADES}")
        if not self.duration_s > 0:
            raise ValueError("duration_s must be > 0")
        if self.gnss_outage_mode not in ("nofix", "silent"):
            raise ValueError("gnss_outage_mode must be 'nofix' or 'silent'")
        if self.layout not in ("velodyne", "ouster"):
            raise ValueError("layout must be 'velodyne' or 'ouster'")
        if not 0 <= self.stops <= 3:
            raise ValueError("stops must be within [0, 3]")
        if self.speed_mps is not None and not 0.5 <= self.speed_mps <= 40.0:
            raise ValueError("speed_mps must be within [0.5, 40]")

    def replace(self, **changes) -> SimConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def effective_world_seed(self) -> int:
        """The seed of the world layout."""
        return self.seed if self.world_seed is None else int(self.world_seed)
