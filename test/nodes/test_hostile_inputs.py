"""The hostile corpus (lidar_registration.faults) through every node, size caps, floods.

Each node runs on the replay backend fed by a plausible synthetic drive (hostile_harness):
warmed up so that good messages are used, then every corpus item of a type the node
subscribes is put into the stream between two good messages. For every (node, item):
no exception escapes and none is counted (an ``exception`` rejection means a missing
check), the expectation of the item holds (rejected with a specific reason / used /
either), a rejection is visible in the node's ``/diagnostics`` values, and the good
messages after it are still processed with nothing else rejected. A node whose state an
item disturbs is rebuilt before the next item (so one finding does not hide others).
A known gap goes into FINDINGS (``xfail(strict=True)`` with the finding, documented in
docs/RELIABILITY.md "Findings"): fixing the node flips it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hostile_harness as hh  # noqa: E402

from lidar_registration import msgs  # noqa: E402
from lidar_registration.faults import hostile_corpus, velodyne_cloud  # noqa: E402
from lidar_registration.msgs import pointcloud2 as pc2  # noqa: E402

LAYOUT = ["truncated_data", "extra_data", "row_step_too_small", "field_past_point_step",
          "overlapping_fields", "duplicate_field", "unknown_datatype", "zero_count",
          "giant_width_height", "no_xyz", "xyz_integer", "zero_point_step"]

#: item -> expectation for every node: "reject", "use" or "either"
DEFAULT = {name: "reject" for name in LAYOUT}
DEFAULT.update({
    "zero_points": "either", "some_nan_inf": "use", "all_nan": "either",
    "times_outside_sweep": "either", "time_nan": "either", "time_wrong_type": "either",
    "absurd_coordinates": "either", "stamp_zero": "reject", "empty_frame_id": "either",
    "imu_nan_accel": "reject", "imu_inf_gyro": "reject", "imu_zero_quaternion": "either",
    "imu_time_backwards": "reject", "imu_absurd_accel": "reject",
    "imu_gyro_cov_unknown": "either",
    "stamp_nanosec_overflow": "reject", "imu_stamp_nanosec_overflow": "reject",
    "fix_no_fix": "reject", "fix_nan": "reject", "fix_cov_unknown": "either",
    "fix_out_of_range": "reject", "fix_time_backwards": "reject",
    "fix_negative_cov": "either",  # georeference: status-default covariance, counted
    "odom_wrong_frame": "either", "odom_wrong_child": "either",
    "odom_zero_quaternion": "reject", "odom_nan_twist": "either",
})
#: per node, where the node's use of the input differs from the default
OVERRIDE = {
    "georeference": {"times_outside_sweep": "reject",   # the sweep times place the points
                     "odom_zero_quaternion": "either",  # only the forward speed is used
                     "odom_nan_twist": "reject"},
    "motion_correction": {"times_outside_sweep": "reject", "imu_nan_accel": "either",
                          "imu_absurd_accel": "either",  # only the angular rate is used
                          "odom_nan_twist": "reject"},
    "obstacle_detection": {"stamp_zero": "either"},      # no time-dependent state per cloud
    "map_building": {"odom_wrong_frame": "reject"},      # the prior must be in the map frame
}

#: known gaps: (node, item) -> the finding (docs/RELIABILITY.md "Open findings")
FINDINGS: dict[tuple[str, str], str] = {}  # all found so far are fixed (F1-F5, F7)


def expectation(node: str, item: str) -> str:
    return OVERRIDE.get(node, {}).get(item, DEFAULT[item])


def _run_corpus(name: str) -> tuple[hh.Harness, dict[str, hh.Outcome], int]:
    h = hh.Harness(name)
    h.warm_up()
    outcomes: dict[str, hh.Outcome] = {}
    rebuilt = 0
    for item in h.corpus_names():
        topic, typename, msg, t_log = h.hostile(item)
        out = h.deliver(topic, typename, msg, t_log=t_log)
        outcomes[item] = out
        if not out.clean or out.result == "pending":
            h = hh.Harness(name)  # isolate the next item from this one's damage
            h.warm_up()
            rebuilt += 1
    return h, outcomes, rebuilt


_CACHE: dict[str, tuple] = {}


def corpus_run(name: str) -> tuple[hh.Harness, dict[str, hh.Outcome], int]:
    if name not in _CACHE:
        _CACHE[name] = _run_corpus(name)
    return _CACHE[name]


def _cases() -> list:
    cases = []
    names = {it.name: it.typename for it in hostile_corpus(hh.T0_NS)}
    for node, subs in hh.SUBSCRIPTIONS.items():
        for item, typename in names.items():
            if hh.KIND_OF_TYPE[typename] not in subs:
                continue
            marks = []
            if (node, item) in FINDINGS:
                marks.append(pytest.mark.xfail(strict=True, reason=FINDINGS[(node, item)]))
            cases.append(pytest.param(node, item, marks=marks, id=f"{node}-{item}"))
    return cases


def test_corpus_is_large_and_covers_every_input_type():
    items = hostile_corpus(hh.T0_NS)
    assert len(items) >= 30
    assert {hh.KIND_OF_TYPE[it.typename] for it in items} == {"cloud", "imu", "fix", "odom"}
    assert set(DEFAULT) == {it.name for it in items}


@pytest.mark.parametrize(("node", "item"), _cases())
def test_hostile_item(node, item):
    _h, outcomes, _ = corpus_run(node)
    out = outcomes[item]
    assert "exception" not in out.reasons, f"{node} lacks a check for {item}: {out.detail}"
    assert out.result != "pending", f"{item} still held after {out.settle_s} s"
    want = expectation(node, item)
    if want == "reject":
        assert out.result == "rejected", f"{item} was {out.result}, expected a rejection"
    elif want == "use":
        assert out.result == "used", f"{item} was {out.result} {out.reasons}: {out.detail}"
    for reason in out.reasons:
        assert reason and reason == reason.lower() and " " not in reason  # a short code
        assert f"input {out.topic} rejected {reason}" in out.diag_keys, out.diag_keys
    assert out.clean, (f"good messages around {item}: {out.good_used}/{out.good_before} "
                       f"used, other rejections {out.other_rejections}")


@pytest.mark.parametrize("node", ["georeference", "motion_correction"])
def test_implausible_sweep_rejected_on_arrival(node):
    """A cloud whose per-point times span 100 s is rejected at once ('sweep_too_long'),
    not held until a timeout under a misleading reason (fixed F7)."""
    _h, outcomes, _ = corpus_run(node)
    out = outcomes["times_outside_sweep"]
    assert out.result == "rejected" and out.reason == "sweep_too_long", out
    assert out.settle_s == 0.0


def test_layout_faults_get_the_decoder_reason_on_every_node():
    """Malformed layouts are rejected by every node with the same validate_cloud reason."""
    expected = {}
    good = velodyne_cloud(hh.T0_NS)
    for it in hostile_corpus(hh.T0_NS):
        if it.name in LAYOUT:
            with pytest.raises(pc2.CloudError) as exc:
                pc2.validate_cloud(it.msg)
            expected[it.name] = exc.value.reason
    pc2.validate_cloud(good)
    for node in hh.NODES:
        _h, outcomes, _ = corpus_run(node)
        got = {n: outcomes[n].reason for n in LAYOUT}
        assert got == expected, node


@pytest.mark.parametrize("node", hh.NODES)
def test_every_message_accounted_after_the_corpus(node, tmp_path):
    """After the corpus and the end of the run, received == used + rejected on every
    topic (nothing pending, nothing lost), and /diagnostics shows the totals. (The node
    instance is the last one of the corpus run: one rebuilt after an item that disturbed
    it, see _run_corpus; a lost message is caught per item as 'still held'.)"""
    h, _outcomes, _ = corpus_run(node)
    h.play_for(3.0)
    h.node.finalize(tmp_path)
    acc = h.node.inputs.as_dict()
    assert h.node.inputs.balanced(), acc
    assert all(v["pending"] == 0 for v in acc.values()), acc
    h.node.publish_diagnostics()
    status = [s for a in h.diag for s in a.status if s.name == h.node.get_name()][-1]
    values = {kv.key: kv.value for kv in status.values}
    for topic, c in acc.items():
        assert values[f"input {topic} received"] == str(c["received"])
        assert values[f"input {topic} rejected"] == str(c["rejected"])


def test_map_not_corrupted_by_the_corpus():
    """No hostile cloud or odometry puts points far from the driven path into the map."""
    h, outcomes, _ = corpus_run("map_building")
    pts = h.node.mapper.points()
    xyz = np.asarray(pts[:, :3] if isinstance(pts, np.ndarray) else pts.xyz, float)
    assert len(xyz) > 0 and np.all(np.isfinite(xyz))
    path = h.sy.truth_p[h.sy.truth_t_ns <= h.now_ns]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(path[:, :2]).query(xyz[:, :2])
    # the synthetic clouds are 10 m cylinders around the vehicle: nothing beyond ~15 m
    assert d.max() < 15.0, f"map point {d.max():.1f} m from the path"


@pytest.mark.parametrize("node", ["georeference", "motion_correction", "temporal_fusion",
                                  "obstacle_detection", "map_building"])
def test_malformed_stamp_rejected_with_its_reason(node):
    """A header stamp with nanosec >= 1e9 is refused as ``bad_stamp`` by the runtime,
    before the node sees it, on every node (fixed F6: it used to count as +1 s)."""
    _h, outcomes, _ = corpus_run(node)
    assert outcomes["stamp_nanosec_overflow"].reason == "bad_stamp"


@pytest.mark.parametrize("node", ["georeference", "motion_correction", "temporal_fusion",
                                  "obstacle_detection", "map_building"])
def test_duplicate_cloud_processed_once_by_every_node(node):
    """The same cloud delivered twice: the copy is rejected ``duplicate_stamp`` and no
    further work is done for it (fixed F8b), and the stream goes on."""
    h = hh.Harness(node)
    h.warm_up()
    topic, typename, msg, t_log = h.hostile("some_nan_inf")  # a usable cloud
    first = h.deliver(topic, typename, msg, t_log=t_log)
    assert first.result == "used", first
    again = h.deliver(topic, typename, msg, t_log=t_log + 1_000_000)
    assert again.result == "rejected" and again.reason == "duplicate_stamp", again
    assert again.clean, again


# ---------------------------------------------------------------------------- size caps


def test_oversized_cloud_rejected_by_every_node_without_decoding():
    """A 5,000,001-point cloud (over the points cap) is refused before any decoding."""
    n = pc2.DEFAULT_MAX_POINTS + 1
    header = msgs.make_header(hh.T0_NS + 10**9, "lidar")
    fields = [msgs.PointField(name=c, offset=4 * i, datatype=7, count=1)
              for i, c in enumerate("xyz")]
    cloud = msgs.PointCloud2(header=header, height=1, width=n, fields=fields,
                             is_bigendian=False, point_step=12, row_step=12 * n,
                             data=np.zeros(12 * n, np.uint8), is_dense=True)
    for node in hh.NODES:
        h = hh.Harness(node)
        topic = h.subs["cloud"]
        out = h.deliver(topic, hh.CLOUD, cloud, window_s=0.2, t_log=hh.T0_NS + 10**9)
        assert out.result == "rejected" and out.reason == "too_many_points", (node, out)


# ---------------------------------------------------------------------------- floods

FLOOD = 60


def _flood(h: hh.Harness, n: int = FLOOD, points: int = 2000) -> dict:
    topic = h.subs["cloud"]
    frame = "map" if h.name == "map_building" else "lidar"
    t = h.now_ns
    for k in range(n):
        t += 100_000_000
        cloud = velodyne_cloud(t, n=points, frame_id=frame, seed=k)
        h.ctx.inject(topic, hh.CLOUD, cloud, t + 103_000_000)
    return h.node.inputs.as_dict()[topic.lstrip("/")]


@pytest.mark.parametrize(("node", "queue_attr", "bound", "reasons"), [
    ("georeference", "waiting", 10, {"queue_full", "no_trajectory"}),
    ("motion_correction", "pending", 8, {"ego_motion_timeout", "ego_motion_not_covering"}),
    ("temporal_fusion", "pending", 8, {"no_odometry"}),
    ("map_building", "pending", 8, {"no_odometry"}),
])
def test_flood_while_not_ready_is_bounded_and_rejected(node, queue_attr, bound, reasons):
    """Clouds arriving while the node cannot process them (no trajectory / no odometry /
    ego-motion stalled) wait in a bounded queue; the overflow is rejected with a reason."""
    h = hh.Harness(node)
    if node == "motion_correction":  # IMU and odometry arrive once, then stall
        h.play_for(0.3)
    before = h.node.inputs.as_dict().get(h.subs["cloud"].lstrip("/"), {}).get("received", 0)
    c = _flood(h)
    queue = getattr(h.node, queue_attr)
    assert len(queue) <= bound, f"{node}.{queue_attr} holds {len(queue)} clouds"
    assert c["received"] == FLOOD + before
    assert c["pending"] <= bound
    assert c["used"] + c["rejected"] + c["pending"] == c["received"]
    assert c["rejected"] >= c["received"] - bound - c["used"]
    assert set(c["rejected_by_reason"]) <= reasons and c["rejected"] > 0, c


def test_georeference_queue_memory_bounded():
    """The georeference wait queue holds at most max_waiting_clouds decoded clouds: a
    flood of 200 clouds of 20,000 points grows the held bytes no further than that."""
    h = hh.Harness("georeference", overrides={"max_waiting_clouds": 5})
    sizes = []
    t = hh.T0_NS
    for k in range(200):
        t += 100_000_000
        h.ctx.inject("/points", hh.CLOUD, velodyne_cloud(t, n=20_000, seed=k % 7), t)
        sizes.append(sum(len(item[0].data) + item[1].nbytes + item[2].nbytes
                         for item in h.node.waiting))
    assert len(h.node.waiting) <= 5
    per_cloud = 20_000 * (22 + 22 + 8)  # message bytes, decoded copy, stamps
    assert max(sizes) <= 5 * per_cloud * 1.01
    assert h.node.inputs.as_dict()["points"]["rejected_by_reason"].get("queue_full", 0) >= 190


# ---------------------------------------------------------------------------- byte order


@pytest.mark.parametrize("node", hh.NODES)
def test_big_endian_cloud_is_settled(node):
    """A valid big-endian cloud (is_bigendian = true) is used, or rejected with a reason;
    never held for ever or lost (found by test_node_fuzz: F5, fixed in motion_correction)."""
    h = hh.Harness(node)
    h.warm_up()
    h.align("cloud")
    stamp = h.now_ns + 4_500_000
    good = velodyne_cloud(stamp, n=400, frame_id=h.cloud_frame)
    if node == "map_building":
        good = h._to_vehicle(good)
    arr = pc2.read_points(good)
    # xyz + intensity, no time field (motion_correction then appends one)
    big = np.zeros(len(arr), [("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("intensity", ">f4")])
    for c in big.dtype.names:
        big[c] = arr[c]
    cloud = pc2.create_cloud_from_array(good.header, big)
    assert cloud.is_bigendian
    out = h.deliver(h.subs["cloud"], hh.CLOUD, cloud, t_log=stamp)
    assert out.result in ("used", "rejected") and "exception" not in out.reasons, out
    assert out.clean, out
