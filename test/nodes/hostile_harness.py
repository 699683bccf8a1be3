"""Drive one node with a plausible synthetic input stream and deliver hostile messages into it.

Each harness knows the node's input topics and produces a stream of good messages (IMU,
odometry, GNSS fixes, clouds) on data time, so the node is warmed up (trajectory ready,
odometry covering the clouds) and good messages are ``used``. ``deliver`` puts one bad
message into the stream and plays ``window_s`` of good data after it, then reports how the
bad message ended (used / pending / rejected with which reason) and whether the good
messages after it were still processed. Shared by test_hostile_inputs.py and
test_node_fuzz.py.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lidar_registration import msgs
from lidar_registration.faults import velodyne_cloud
from lidar_registration.geodesy import Datum, LocalFrame
from lidar_registration.msgs.convert import make_odometry
from lidar_registration.nodes import node_class
from lidar_registration.runtime import Node, QoS
from lidar_registration.runtime.replay import ReplayContext

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
import gnss_synth as gs  # noqa: E402

T0_NS = gs.T0_NS
DATUM = Datum(48.1351, 11.5820, 520.0)
CLOUD = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
FIX = "sensor_msgs/msg/NavSatFix"
ODOM = "nav_msgs/msg/Odometry"

#: node -> {kind: topic it subscribes}
SUBSCRIPTIONS: dict[str, dict[str, str]] = {
    "georeference": {"cloud": "/points", "imu": "/imu/data", "fix": "/gnss/fix",
                     "odom": "/odom"},
    "motion_correction": {"cloud": "/points", "imu": "/imu/data", "odom": "/odom"},
    "temporal_fusion": {"cloud": "/points/deskewed", "odom": "/odom"},
    "obstacle_detection": {"cloud": "/points/fused", "odom": "/odom"},
    "map_building": {"cloud": "/points/georeferenced", "odom": "/odometry/georeferenced"},
}
KIND_OF_TYPE = {CLOUD: "cloud", IMU: "imu", FIX: "fix", ODOM: "odom"}
NODES = list(SUBSCRIPTIONS)


def imu_msg(stamp_ns: int, accel, gyro, frame: str = "base_link") -> Any:
    """A plain Imu message (orientation unknown: covariance[0] = -1)."""
    no = np.zeros(9)
    no[0] = -1.0
    return msgs.Imu(header=msgs.make_header(int(stamp_ns), frame),
                    orientation=msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=no,
                    angular_velocity=msgs.Vector3(x=float(gyro[0]), y=float(gyro[1]),
                                                  z=float(gyro[2])),
                    angular_velocity_covariance=np.zeros(9),
                    linear_acceleration=msgs.Vector3(x=float(accel[0]), y=float(accel[1]),
                                                     z=float(accel[2])),
                    linear_acceleration_covariance=np.zeros(9))


def fix_msg(stamp_ns: int, lat: float, lon: float, h: float, sigma: float = 0.02) -> Any:
    return msgs.NavSatFix(header=msgs.make_header(int(stamp_ns), "gnss"),
                          status=msgs.NavSatStatus(status=2, service=1), latitude=float(lat),
                          longitude=float(lon), altitude=float(h),
                          position_covariance=np.diag([sigma ** 2] * 3).reshape(9),
                          position_covariance_type=2)


@dataclass
class Outcome:
    """How one bad message ended and what happened around it."""

    topic: str
    result: str                       # "used", "pending", "rejected"
    reasons: dict[str, int] = field(default_factory=dict)
    good_before: int = 0              # good messages of that topic in the window
    good_used: int = 0                # ... of which used (bad one excluded)
    other_rejections: dict[str, dict[str, int]] = field(default_factory=dict)
    diag_keys: set[str] = field(default_factory=set)
    settle_s: float = 0.0             # data time the bad message was held before its fate
    detail: str = ""                  # the rejection detail

    @property
    def clean(self) -> bool:
        """The good messages around the bad one were all processed, none rejected."""
        return not self.other_rejections and self.good_used >= max(1, self.good_before - 1)

    @property
    def reason(self) -> str | None:
        return next(iter(self.reasons), None)


class Harness:
    """One node on a ReplayContext fed by a synthetic 10 m/s drive."""

    def __init__(self, name: str, overrides: dict[str, Any] | None = None,
                 duration_s: float = 120.0, cloud_points: int = 400,
                 gnss_outage_s: tuple[float, float] | None = None) -> None:
        logging.getLogger("lidar_registration").setLevel(logging.CRITICAL)
        self.name = name
        self.subs = SUBSCRIPTIONS[name]
        self.ctx = ReplayContext()
        params = {"use_sim_time": True}
        if name == "georeference":
            params.update({"fusion.accel_noise": 0.005, "fusion.gyro_noise": 1e-4})
        if name == "map_building":  # the planar map is not under test here (and slow)
            params["planes.enabled"] = False
        params.update(overrides or {})
        self.node = node_class(name)(context=self.ctx, parameter_overrides=params)
        self.probe = Node("probe", context=self.ctx)
        self.diag: list[Any] = []
        self.probe.create_subscription("diagnostic_msgs/msg/DiagnosticArray", "/diagnostics",
                                       self.diag.append, QoS.default(100))
        self.cloud_points = cloud_points
        self.sy = gs.make(gs.straight(speed=10.0, heading_deg=30.0), duration_s=duration_s,
                          imu_hz=100.0, fix_hz=5.0, fix_sigma=0.02, odom_hz=50.0, seed=3,
                          outage=gnss_outage_s)
        self.enu = LocalFrame(DATUM)
        self.lat, self.lon, self.h = self.enu.from_map(self.sy.fix_enu)
        self._events = self._schedule()
        self._k = 0
        self.now_ns = T0_NS
        self.good_sent: dict[str, int] = {}
        self.cloud_frame = "map" if name == "map_building" else "lidar"

    # -- the good stream ---------------------------------------------------------------
    def _schedule(self) -> list[tuple[int, int, str, int]]:
        sy = self.sy
        ev: list[tuple[int, int, str, int]] = []
        if "imu" in self.subs:
            ev += [(int(t), 0, "imu", i) for i, t in enumerate(sy.imu_t_ns)]
        if "fix" in self.subs:
            ev += [(int(t) + 20_000_000, 1, "fix", i) for i, t in enumerate(sy.fix_t_ns)]
        if "odom" in self.subs:
            ev += [(int(t) + 1_000_000, 2, "odom", i) for i, t in enumerate(sy.odom_t_ns)]
        # clouds at 10 Hz, logged when the sweep is complete
        n = int((sy.imu_t_ns[-1] - T0_NS) / 1e8) - 2
        ev += [(T0_NS + k * 100_000_000 + 103_000_000, 3, "cloud", k) for k in range(1, n)]
        ev.sort()
        return ev

    def _pose(self, stamp_ns: int) -> np.ndarray:
        sy = self.sy
        i = int(np.clip(np.searchsorted(sy.truth_t_ns, stamp_ns), 0, len(sy.truth_t_ns) - 1))
        T = np.eye(4)
        T[:3, :3] = sy.truth_R[i]
        T[:3, 3] = sy.truth_p[i]
        return T

    def good_message(self, kind: str, i: int) -> tuple[str, str, Any]:
        sy = self.sy
        if kind == "imu":
            return self.subs["imu"], IMU, imu_msg(sy.imu_t_ns[i], sy.accel[i], sy.gyro[i])
        if kind == "fix":
            return self.subs["fix"], FIX, fix_msg(sy.fix_t_ns[i], self.lat[i], self.lon[i],
                                                  self.h[i])
        if kind == "odom":
            t = int(sy.odom_t_ns[i])
            if self.name == "map_building":
                cov = np.diag([0.02 ** 2] * 3 + [0.002 ** 2] * 3)
                msg = make_odometry(self._pose(t), t, "map", "base_link", cov,
                                    twist_linear=np.array([10.0, 0.0, 0.0]))
            else:
                T = self._pose(t)
                msg = make_odometry(T, t, "odom", "base_link",
                                    twist_linear=np.array([sy.odom_speed[i], 0.0, 0.0]),
                                    twist_cov6=np.eye(6) * 1e-4)
            return self.subs["odom"], ODOM, msg
        stamp = T0_NS + i * 100_000_000
        cloud = velodyne_cloud(stamp, n=self.cloud_points, frame_id=self.cloud_frame, seed=i,
                               sweep_s=0.099)
        if self.name == "map_building":  # a georeferenced cloud: around the vehicle
            arr = np.array(__import__("lidar_registration.msgs.pointcloud2",
                                      fromlist=["x"]).read_points(cloud), copy=True)
            p = self._pose(stamp)[:3, 3]
            arr["x"] += p[0]
            arr["y"] += p[1]
            arr["z"] += p[2]
            from lidar_registration.msgs import pointcloud2 as pc2

            cloud = pc2.create_cloud_from_array(cloud.header, arr)
        return self.subs["cloud"], CLOUD, cloud

    def play_until(self, t_ns: int) -> None:
        """Deliver the good stream up to log time ``t_ns``."""
        while self._k < len(self._events) and self._events[self._k][0] <= t_ns:
            t_log, _, kind, i = self._events[self._k]
            self._k += 1
            topic, typename, msg = self.good_message(kind, i)
            self.ctx.inject(topic, typename, msg, t_log)
            self.good_sent[topic] = self.good_sent.get(topic, 0) + 1
            self.now_ns = t_log

    def play_for(self, dt_s: float) -> None:
        self.play_until(self.now_ns + int(dt_s * 1e9))

    def align(self, kind: str) -> None:
        """Play until the last good message delivered is of ``kind`` (a bad message of that
        kind stamped a few ms later then lies between two good ones)."""
        while self._k < len(self._events) and (self._k == 0
                                                or self._events[self._k - 1][2] != kind):
            self.play_until(self._events[self._k][0])

    def warm_up(self, max_s: float = 15.0) -> None:
        """Play until a good cloud has been used (georeference: fusion initialised)."""
        key = self.subs["cloud"].lstrip("/")
        while self.now_ns - T0_NS < max_s * 1e9:
            self.play_for(0.5)
            if self.node.inputs.as_dict().get(key, {}).get("used", 0) >= 3:
                self.play_for(0.5)
                return
        raise RuntimeError(f"{self.name}: no cloud used after {max_s} s of warm-up: "
                           f"{self.node.inputs.as_dict()}")

    # -- bad messages ------------------------------------------------------------------
    def counts(self) -> dict[str, dict[str, Any]]:
        return {t: dict(v, rejected_by_reason=dict(v["rejected_by_reason"]))
                for t, v in self.node.inputs.as_dict().items()}

    def deliver(self, topic: str, typename: str, msg: Any, window_s: float = 0.5,
                t_log: int | None = None, settle_s: float = 3.0) -> Outcome:
        """Inject ``msg``, play ``window_s`` of good data and, while the bad message is still
        held (deferred), up to ``settle_s`` more; report its fate and the good traffic."""
        key = topic.lstrip("/")
        before = self.counts()
        t_log = self.now_ns + 500_000 if t_log is None else t_log
        self.ctx.inject(topic, typename, msg, t_log)
        mid = self.counts()
        good0 = self.good_sent.get(topic, 0)
        self.play_for(window_s)
        b = before.get(key, {"used": 0, "pending": 0})
        deferred = mid[key]["pending"] > b.get("pending", 0)
        waited = 0.0
        while deferred and self.node.inputs.pending.get(key, 0) > b.get("pending", 0) \
                and waited < settle_s:
            self.play_for(0.1)
            waited += 0.1
        after = self.counts()

        def delta(a: dict, c: dict, t: str) -> dict[str, int]:
            ra = a.get(t, {}).get("rejected_by_reason", {})
            rb = c.get(t, {}).get("rejected_by_reason", {})
            return {r: n - rb.get(r, 0) for r, n in ra.items() if n != rb.get(r, 0)}

        reasons = delta(mid, before, key)
        late = delta(after, mid, key)
        bad_used = 0
        if reasons:
            result = "rejected"
        elif deferred:
            if after[key]["pending"] > b.get("pending", 0):
                result = "pending"
            elif late:  # settled later: the (first) rejection on the topic is its fate
                first = next(iter(late))
                reasons = {first: 1}
                late = {r: n - (r == first) for r, n in late.items() if n - (r == first)}
                result = "rejected"
            else:
                result, bad_used = "used", 1
        else:
            result, bad_used = "used", 1
        used_delta = after[key]["used"] - b.get("used", 0)
        others = {t: delta(after, mid, t) for t in after if t != key and delta(after, mid, t)}
        if late:
            others[key] = late
        self.node.publish_diagnostics()
        mine = [st for arr in self.diag for st in arr.status if st.name == self.node.get_name()]
        keys = {kv.key for kv in mine[-1].values} if mine else set()
        out = Outcome(key, result, reasons, self.good_sent.get(topic, 0) - good0,
                      used_delta - bad_used, others, keys)
        out.settle_s = round(waited, 1) if deferred else 0.0
        out.detail = self.node.inputs.last_rejection.get(key, "") if reasons else ""
        return out

    # -- the corpus, aligned with the stream ------------------------------------------
    def corpus_names(self) -> list[str]:
        from lidar_registration.faults import hostile_corpus

        return [it.name for it in hostile_corpus(T0_NS)
                if KIND_OF_TYPE[it.typename] in self.subs]

    def hostile(self, name: str) -> tuple[str, str, Any, int]:
        """Corpus item ``name`` stamped just after the stream's current time (an odd
        4.5 ms offset: never a duplicate of a good stamp), with the pose/position of the
        vehicle at that time where the item's fault is elsewhere (so that a wrongly
        accepted item is harmful only through its fault). Returns topic, type, msg, t_log."""
        from lidar_registration.faults import hostile_corpus

        kind = KIND_OF_TYPE[next(it.typename for it in hostile_corpus(T0_NS)
                                 if it.name == name)]
        self.align(kind)
        stamp = self.now_ns + 4_500_000
        item = next(it for it in hostile_corpus(stamp) if it.name == name)
        msg = item.msg
        kind = KIND_OF_TYPE[item.typename]
        if kind == "fix" and name in ("fix_cov_unknown", "fix_negative_cov",
                                      "fix_time_backwards"):
            t = msgs.stamp_to_ns(msg.header.stamp)
            i = int(np.clip(np.searchsorted(self.sy.fix_t_ns, t), 0, len(self.lat) - 1))
            msg.latitude, msg.longitude, msg.altitude = (float(self.lat[i]),
                                                         float(self.lon[i]),
                                                         float(self.h[i]))
        if kind == "cloud" and self.name == "map_building":
            msg = self._to_vehicle(msg)
        if kind == "odom":
            from lidar_registration.msgs.convert import matrix_to_pose

            pose = matrix_to_pose(self._pose(stamp))
            msg.pose.pose.position = pose.position
            if name != "odom_zero_quaternion":
                msg.pose.pose.orientation = pose.orientation
            if self.name == "map_building" and name != "odom_wrong_frame":
                msg.header.frame_id = "map"
            if name != "odom_nan_twist":
                msg.twist.twist.linear = msgs.Vector3(x=10.0, y=0.0, z=0.0)
        return self.subs[kind], item.typename, msg, stamp

    def _to_vehicle(self, cloud: Any) -> Any:
        """A georeferenced (map frame) version of a sensor-frame corpus cloud: the points
        moved to the vehicle's position, the fault kept. Undecodable clouds unchanged."""
        from lidar_registration.msgs import pointcloud2 as pc2

        try:
            pc2.validate_cloud(cloud)
            arr = np.array(pc2.read_points(cloud), copy=True).reshape(-1)
        except pc2.CloudError:
            return cloud
        if len(arr) == 0:
            return cloud
        p = self._pose(msgs.stamp_to_ns(cloud.header.stamp) or self.now_ns)[:3, 3]
        for c, v in zip("xyz", p):
            arr[c] = arr[c] + v
        return pc2.create_cloud_from_array(cloud.header, arr)
