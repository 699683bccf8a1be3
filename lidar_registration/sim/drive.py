"""``simulate_drive(config) -> Drive``: the whole simulation as numpy arrays (no I/O)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .config import EPOCH_NS, GNSS_GRADE_PARAMS, Calibration, SimConfig
from .geodesy import LocalEnu
from .lidar import LidarModel, Raycaster, make_lidar
from .mesh import LABEL_OBJECT_BASE
from .sensors import GnssData, ImuData, OdomData, simulate_gnss, simulate_imu, simulate_odometry
from .trajectory import Trajectory, speed_profile
from .world import World, add_traffic, build_world

log = logging.getLogger(__name__)

#: The 4layer sensor sits on the front bumper; the spinning ones on the roof.
BUMPER_CALIBRATION = Calibration(lever_arm_m=(1.95, -0.15, -0.05))


@dataclass
class Scan:
    """One published sweep and its per-point truth (same order)."""

    stamp_ns: int                  # header stamp, LiDAR clock, sweep start
    start_true_ns: int             # sweep start, true clock
    points_lidar: np.ndarray       # (N, 3) float32 measured
    intensity: np.ndarray          # (N,) float32
    ring: np.ndarray               # (N,) uint16 (layer for 4layer)
    laser: np.ndarray              # (N,) uint8 firing index (elevation table row)
    column: np.ndarray             # (N,) uint16
    rel_time_ns: np.ndarray        # (N,) int64, relative to the sweep start
    true_range_m: np.ndarray       # (N,) float64 noise-free
    label: np.ndarray              # (N,) int32
    hit_enu: np.ndarray            # (N, 3) float64 noise-free hit points
    objects: list                  # truth boxes at the sweep mid-time
    stationary: bool
    plane_id: np.ndarray | None = None  # (N,) int32 truth planar surface (-1: none)

    @property
    def point_stamps_ns(self) -> np.ndarray:
        """Per-point true-clock times."""
        return self.start_true_ns + self.rel_time_ns


@dataclass
class Drive:
    """A simulated drive."""

    config: SimConfig
    world: World
    trajectory: Trajectory
    lidar: LidarModel
    calibration: Calibration
    nominal_calibration: Calibration
    enu: LocalEnu
    imu: ImuData
    gnss: GnssData | None
    odom: OdomData
    scans: list
    gnss_outages_s: list = field(default_factory=list)   # [(start, end)] s since the start
    control_observations: list = field(default_factory=list)

    def t_to_ns(self, t_s) -> np.ndarray:
        """Drive seconds -> absolute true-clock ns."""
        return EPOCH_NS + np.round(np.asarray(t_s) * 1e9).astype(np.int64)

    @property
    def T_base_lidar(self) -> np.ndarray:
        """True mounting of the LiDAR."""
        return _T_from_calib(self.calibration)


def _T_from_calib(cal: Calibration) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", cal.boresight_rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = cal.lever_arm_m
    return T


def _nominal_from(cal: Calibration) -> Calibration:
    """A user's starting point: a few cm off in the lever arms, zero boresight / offset."""
    return Calibration(
        lever_arm_m=tuple(np.round(np.add(cal.lever_arm_m, [-0.03, 0.04, -0.05]), 3)),
        boresight_rpy_deg=(0.0, 0.0, 0.0),
        gnss_lever_arm_m=tuple(np.round(np.add(cal.gnss_lever_arm_m, [0.04, -0.03, 0.05]), 3)),
        lidar_clock_offset_s=0.0, odom_scale=1.0)


def _intervals(mask, t):
    """[(start, end)] of True runs of mask sampled at t."""
    out = []
    if not mask.any():
        return out
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1):
        out.append((float(t[a]), float(t[b])))
    return out


def simulate_drive(config: SimConfig) -> Drive:
    """Simulate a whole drive. Deterministic for a given config (seed included)."""
    seeds = np.random.SeedSequence([config.seed, 20240603]).spawn(6)
    rng_imu, rng_gnss, rng_lidar, rng_odom, rng_traffic, _ = (np.random.default_rng(s)
                                                              for s in seeds)
    calib = config.calibration
    if config.sensor == "4layer" and calib == Calibration():
        calib = BUMPER_CALIBRATION
    nominal = config.nominal_calibration
    if nominal == SimConfig.__dataclass_fields__["nominal_calibration"].default:
        nominal = _nominal_from(calib)
    lidar = make_lidar(config.sensor, config.lidar_rate_hz, config.horizontal_resolution_deg)

    # Route long enough for the drive at the fastest plausible speed.
    probe_speed = config.speed_mps or {"urban": 10.0, "highway": 20.0, "corridor": 1.8}[
        config.scenario]
    world = build_world(config.scenario, probe_speed * 1.3 * config.duration_s + 30.0 +
                        config.start_offset_m, config.effective_world_seed, config.stops)
    cruise = config.speed_mps or world.cruise_mps
    t, s_abs, v, a = speed_profile(world.centerline, config.duration_s, cruise,
                                   config.stationary_start_s, config.stationary,
                                   world.slow_zones, a_lat_max=world.a_lat_max,
                                   initial_speed=config.initial_speed_mps,
                                   s_start=world.start_station + config.start_offset_m,
                                   stops=[(st, config.stop_duration_s) for st, _ in world.stops])
    s = s_abs - world.start_station
    traj = Trajectory.from_centerline(world.centerline, world.terrain, t, s_abs, v, a,
                                      world.lane_offset + config.lane_offset_m)
    add_traffic(world, t, s, config.effective_world_seed * 1000 + config.seed)
    enu = LocalEnu(*config.origin)
    caster = Raycaster(world.vertices, world.triangles, config.raycast_threads)

    # IMU.
    t_imu = np.arange(0.0, config.duration_s, 1.0 / config.imu_rate_hz)
    imu = simulate_imu(traj, t_imu, config.imu_grade, config.imu_rate_hz, rng_imu)
    # GNSS: sky visibility from the antenna (straight up), reacquisition, requested outages.
    t_gnss = np.arange(0.0, config.duration_s, 1.0 / config.gnss_rate_hz)
    antenna = traj.position(t_gnss) + traj.rotation(t_gnss).apply(calib.gnss_lever_arm_m)
    up = np.tile([0.0, 0.0, 1.0], (len(t_gnss), 1))
    blocked = caster.hits_anything(antenna, up, world.sky_blocking)
    reacq = GNSS_GRADE_PARAMS[config.gnss_grade]["reacquire_s"]
    outage = blocked.copy()
    for t0, t1 in _intervals(blocked, t_gnss):
        outage |= (t_gnss >= t0) & (t_gnss <= t1 + reacq)
    for start, dur in config.gnss_outages:
        outage |= (t_gnss >= start) & (t_gnss < start + dur)
    gnss = None
    outages = []
    if not config.no_gnss:
        gnss = simulate_gnss(traj, t_gnss, np.asarray(calib.gnss_lever_arm_m), config.gnss_grade,
                             enu, outage, rng_gnss, config.gnss_frame_offset)
        outages = _intervals(outage, t_gnss)    # [first, last] epoch without a fix
    # Odometry.
    t_odom = np.arange(0.0, config.duration_s, 1.0 / config.odom_rate_hz)
    odom = simulate_odometry(traj, t_odom, calib.odom_scale, rng_odom)
    # LiDAR.
    scans, control = _simulate_lidar(config, world, traj, lidar, calib, caster, rng_lidar, v, t)
    return Drive(config, world, traj, lidar, calib, nominal, enu, imu, gnss, odom, scans,
                 outages, control)


def _simulate_lidar(config, world, traj, lidar, calib, caster, rng, v_profile, t_profile):
    dirs_l, rel_ns, ring, column = lidar.pattern()
    laser = np.tile(np.arange(lidar.n_lasers, dtype=np.uint8), lidar.n_columns)
    rel_u, inv_u = np.unique(rel_ns, return_inverse=True)
    T_bl = _T_from_calib(calib)
    R_bl, a_bl = T_bl[:3, :3], T_bl[:3, 3]
    dirs_bl = dirs_l @ R_bl.T
    period_ns = int(round(lidar.period_s * 1e9))
    phase_ns = 20_000_000
    offset_ns = int(round(calib.lidar_clock_offset_s * 1e9))
    n_sweeps = int((config.duration_s * 1e9 - phase_ns - period_ns) // period_ns) + 1
    label_of = world.labels
    refl_of = world.reflectivity
    target_of = np.zeros(len(world.triangles), np.int32)
    for tid, tris in world.target_triangles.items():
        target_of[tris] = tid
    plane_of = np.full(len(world.triangles), -1, np.int32)
    for pid, tris in world.plane_triangles.items():
        plane_of[tris] = pid
    static_by_id = {o["id"]: o for o in world.static_objects}
    scans, control = [], []
    n_sweeps = max(n_sweeps, 0)
    t_mids = (phase_ns + np.arange(n_sweeps) * period_ns + period_ns / 2) * 1e-9
    obj_states = [obj.state(world.centerline, world.terrain, t_mids)
                  for obj in world.moving_objects]
    for k in range(n_sweeps):
        start_ns = phase_ns + k * period_ns                   # since the drive start
        t_u = (start_ns + rel_u) * 1e-9                      # each distinct firing time
        R_u = traj.rotation_matrices(t_u)
        origin = (traj.position(t_u) + R_u @ a_bl)[inv_u]
        dirs_w = np.einsum("nij,nj->ni", R_u[inv_u], dirs_bl)
        t_mid = (start_ns + period_ns / 2) * 1e-9
        p_mid = traj.position([t_mid])[0]
        dyn, dyn_objs = [], []
        for obj, (pb_all, yaw_all, vel_all) in zip(world.moving_objects, obj_states):
            pb, yaw, vel = pb_all[k], yaw_all[k], vel_all[k]
            if np.linalg.norm(pb[:2] - p_mid[:2]) > lidar.max_range_m + 10:
                continue
            c, s_ = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
            dyn.append((obj.template[0] @ Rz.T + pb, obj.template[1]))
            dyn_objs.append((obj, pb, yaw, vel))
        r, kind, prim, nrm = caster.cast(origin, dirs_w, dyn)
        hit = kind >= 0
        label = np.full(len(r), -1, np.int32)
        refl = np.zeros(len(r))
        st = kind == 0
        label[st] = label_of[prim[st]]
        refl[st] = refl_of[prim[st]]
        for j, (obj, *_rest) in enumerate(dyn_objs):
            sel = kind == j + 1
            label[sel] = LABEL_OBJECT_BASE + obj.id
            refl[sel] = obj.reflectivity
        cosi = np.abs(np.einsum("ij,ij->i", np.nan_to_num(nrm), dirs_w))
        r_max = lidar.max_range_m * np.clip((refl * cosi / 0.6) ** 0.25, 0.15, 1.0)
        valid = hit & (r >= lidar.min_range_m) & (r <= r_max)
        valid &= rng.random(len(r)) >= lidar.dropout
        idx = np.flatnonzero(valid)
        r_true = r[idx]
        r_meas = r_true + lidar.range_sigma_m * rng.standard_normal(len(idx))
        pts = (dirs_l[idx] * r_meas[:, None]).astype(np.float32)
        inten = np.clip(np.round(255.0 * refl[idx] * (0.3 + 0.7 * cosi[idx]) +
                                 2.0 * rng.standard_normal(len(idx))), 0, 255)
        hit_enu = origin[idx] + dirs_w[idx] * r_true[:, None]
        lab = label[idx]
        plane_id = np.full(len(idx), -1, np.int32)
        on_static = kind[idx] == 0
        plane_id[on_static] = plane_of[prim[idx][on_static]]
        # Truth boxes at the mid-time.
        objects = []
        ids, counts = np.unique(lab[lab >= LABEL_OBJECT_BASE] - LABEL_OBJECT_BASE,
                                return_counts=True)
        n_ret = dict(zip(ids.tolist(), counts.tolist()))
        for obj, pb, yaw, vel in dyn_objs:
            objects.append({"id": obj.id, "class": obj.cls,
                            "center_enu": [pb[0], pb[1], pb[2] + obj.size_lwh[2] / 2],
                            "size_lwh": list(obj.size_lwh), "yaw_rad": float(yaw),
                            "velocity_enu": vel.tolist(), "moving": True,
                            "n_returns": int(n_ret.get(obj.id, 0))})
        for oid, o in static_by_id.items():
            if np.linalg.norm(np.asarray(o["center_enu"][:2]) - p_mid[:2]) <= lidar.max_range_m:
                objects.append({**o, "velocity_enu": [0.0, 0.0, 0.0], "moving": False,
                                "n_returns": int(n_ret.get(oid, 0))})
        # Stationary: the LiDAR moves < 10 um and turns < 1 urad during the sweep.
        t_sw = np.linspace(start_ns, start_ns + period_ns, 6) * 1e-9
        stationary = bool(np.max(np.linalg.norm(traj.velocity(t_sw), axis=1)) < 1e-4 and
                          np.max(np.abs(traj.angular_rate_body(t_sw))) < 1e-5 and
                          np.all(np.interp(t_sw, t_profile, v_profile) == 0.0))
        scan = Scan(stamp_ns=int(EPOCH_NS + start_ns - offset_ns),
                    start_true_ns=int(EPOCH_NS + start_ns), points_lidar=pts,
                    intensity=inten.astype(np.float32), ring=ring[idx], laser=laser[idx],
                    column=column[idx],
                    rel_time_ns=rel_ns[idx], true_range_m=r_true, label=lab, hit_enu=hit_enu,
                    objects=objects, stationary=stationary, plane_id=plane_id)
        scans.append(scan)
        if stationary and world.targets:
            tgt = np.zeros(len(idx), np.int32)
            sp = kind[idx] == 0
            tgt[sp] = target_of[prim[idx][sp]]
            R_L = Rotation.from_matrix(R_u[inv_u[idx[0]]] @ R_bl)
            for tid in np.unique(tgt[tgt > 0]):
                sel = np.flatnonzero(tgt == tid)
                c_enu = hit_enu[sel].mean(axis=0)
                c_l = R_L.inv().apply(c_enu - origin[idx[0]])
                control.append({"scan_index": k, "stamp_ns": scan.stamp_ns,
                                "target_id": int(tid), "n_points": int(len(sel)),
                                "point_indices": sel.tolist(),
                                "centroid_lidar_true": c_l.tolist(),
                                "centroid_enu_true": c_enu.tolist()})
    return scans, control
