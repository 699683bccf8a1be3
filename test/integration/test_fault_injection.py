"""Sensor faults and injected hostile messages on a simulated drive, through ``process``.

Each test writes a faulty copy of the short drive (fault_bags / faults.inject_faults),
runs the whole graph over it (replay backend), and checks: the accounting in summary.json
adds up exactly (received == used + rejected + pending, received == the faulty bag's
count), the fault has its documented behaviour and diagnostic (docs/RELIABILITY.md,
"Failure behaviour"), and the georeferenced points are not silently worse against the
simulator's ground truth than those of the clean run.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "nodes"))
import fault_bags as fb  # noqa: E402

from lidar_registration import msgs  # noqa: E402
from lidar_registration.faults import inject_faults  # noqa: E402
from lidar_registration.io.bags import BagReader  # noqa: E402
from lidar_registration.offline import process_bag  # noqa: E402

BAG_INPUTS = {"imu/data", "gnss/fix", "gnss/vel", "odom", "points"}


def _process(bag: Path, out: Path) -> dict:
    logging.getLogger("lidar_registration").setLevel(logging.CRITICAL)
    process_bag(bag, out, progress=False, report=False)
    return json.loads((out / "summary.json").read_text())


def _check_accounting(summary: dict, bag_counts: dict[str, int]) -> None:
    """Every node, every topic: received == used + rejected + pending; a bag topic's
    message count is what each subscribed node received."""
    for name, node in summary["nodes"].items():
        assert node["accounting_balanced"], name
        for topic, c in node["inputs"].items():
            assert c["received"] == c["used"] + c["rejected"] + c["pending"], (name, topic, c)
            assert c["rejected"] == sum(c["rejected_by_reason"].values())
            if topic in BAG_INPUTS:
                assert c["received"] == bag_counts["/" + topic], (name, topic, c)


def _georef_error(run: Path, truth_dir: Path) -> dict:
    from lidar_registration.evaluation import georef
    from lidar_registration.evaluation.truth import load_truth

    return georef.compute(run, load_truth(truth_dir))


def _last_diagnostics(run: Path) -> dict[str, dict[str, str]]:
    """The last /diagnostics values of every node in output.mcap."""
    last: dict[str, dict[str, str]] = {}
    for bm in BagReader(run / "output.mcap").messages(topics=["/diagnostics"]):
        for st in msgs.deserialize(bm.data, bm.typename).status:
            last[st.name] = {kv.key: kv.value for kv in st.values} | {"_level": st.level,
                                                                       "_message": st.message}
    return last


def _faulty_bag(tmp: Path, short_drive: Path, name: str, fn) -> tuple[Path, dict[str, int]]:
    out = tmp / f"{name}.mcap"
    counts = fn(short_drive, out)
    assert counts == {t: i.count for t, i in BagReader(out).topics().items()}
    return out, counts


@pytest.fixture(scope="module")
def clean_error(processed_run: Path, short_drive: Path) -> dict:
    return _georef_error(processed_run, short_drive)


def _not_worse(err: dict, clean: dict, key: str = "georef.rmse_3d_m") -> None:
    assert err[key] is not None and clean[key] is not None
    assert err[key] <= max(1.5 * clean[key], clean[key] + 0.10), (err[key], clean[key])


# ----------------------------------------------------------------------- accounting


@pytest.fixture(scope="module")
def injected_run(short_drive: Path, tmp_path_factory) -> tuple[Path, dict, dict, dict]:
    tmp = tmp_path_factory.mktemp("injected")
    bag = tmp / "faulty.mcap"
    injected = inject_faults(short_drive, bag, every_s=0.1, duplicate_every=25)
    counts = {t: i.count for t, i in BagReader(bag).topics().items()}
    run = tmp / "run"
    return run, _process(bag, run), counts, injected


def test_injected_faults_accounting_adds_up(injected_run, short_drive):
    run, summary, counts, injected = injected_run
    clean = {t: i.count for t, i in BagReader(short_drive).topics().items()}
    for topic, n in injected.items():  # the corpus really went into the bag
        assert counts[topic] == clean[topic] + n
    assert sum(injected.values()) >= 37
    _check_accounting(summary, counts)
    # and the rejections were counted with their reasons
    geo = summary["nodes"]["georeference"]["inputs"]
    assert geo["points"]["rejected"] >= 12 and geo["imu/data"]["rejected"] >= 3
    assert geo["gnss/fix"]["rejected"] >= 3


def test_injected_faults_visible_on_diagnostics(injected_run):
    """The per-node counts on the last /diagnostics message of each node match
    summary.json: every message received is on it, with the rejections by reason counted
    so far. (finalize() runs after the last diagnostics period and may still settle held
    messages, e.g. georeference's end-of-run clouds: those reach summary.json only.)"""
    run, summary, _counts, _ = injected_run
    diag = _last_diagnostics(run)
    shown = 0
    for name, node in summary["nodes"].items():
        values = diag[name]
        for topic, c in node["inputs"].items():
            if topic in BAG_INPUTS:  # bag inputs all arrive before the last period
                assert int(values[f"input {topic} received"]) == c["received"], (name, topic)
            elif f"input {topic} received" not in values:
                continue  # e.g. published by another node's finalize (offline smoothing)
            assert int(values[f"input {topic} received"]) <= c["received"], (name, topic)
            assert int(values[f"input {topic} rejected"]) <= c["rejected"], (name, topic)
            for reason, n in c["rejected_by_reason"].items():
                key = f"input {topic} rejected {reason}"
                if key in values:
                    assert 0 < int(values[key]) <= n, (name, key)
                    shown += 1
    assert shown >= 10


def test_injected_faults_never_counted_as_exception(injected_run):
    """No injected message ends as 'exception' (a missing check) on any node (F3 fixed)."""
    _run, summary, _counts, _ = injected_run
    exc = {(n, t): c["rejected_by_reason"]["exception"]
           for n, node in summary["nodes"].items() for t, c in node["inputs"].items()
           if "exception" in c["rejected_by_reason"]}
    assert not exc, exc


def test_injected_faults_do_not_corrupt_georeferencing(injected_run, short_drive,
                                                       clean_error):
    run, *_ = injected_run
    _not_worse(_georef_error(run, short_drive), clean_error)


# ----------------------------------------------------------------------- sensor faults


@pytest.fixture(scope="module")
def imu_gap_run(short_drive, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("imu_gap")
    bag, counts = _faulty_bag(tmp, short_drive, "imu_gap",
                              lambda b, o: fb.drop(b, o, "/imu/data", 2.0, 1.0))
    assert counts["/imu/data"] <= 0.8 * BagReader(short_drive).topics()["/imu/data"].count
    return tmp / "run", _process(bag, tmp / "run"), counts


def test_imu_gap_of_1s(imu_gap_run, short_drive, clean_error):
    """IMU silent for 1 s: georeference propagates over the gap on the last sample and
    counts it (fusion_stats.imu_gap, a log warning); motion_correction deskews the sweeps
    of the gap from odometry (motion source '...->odom'); every message is accounted and
    the points stay accurate."""
    run, summary, counts = imu_gap_run
    _check_accounting(summary, counts)
    geo = summary["nodes"]["georeference"]["summary"]
    assert geo["fusion_stats"]["imu_gap"] >= 1
    mc = summary["nodes"]["motion_correction"]["summary"]
    assert sum(mc["motion_sources"].values()) == counts["/points"]
    assert any("imu_gap->odom" in s for s in mc["motion_sources"]), mc["motion_sources"]
    _not_worse(_georef_error(run, short_drive), clean_error)


def test_imu_gap_visible_on_diagnostics(imu_gap_run):
    """The gap is counted on georeference's /diagnostics (imu_gaps: 0 before, >= 1 after;
    fixed F10)."""
    run, _summary, _counts = imu_gap_run
    gaps = []
    for bm in BagReader(run / "output.mcap").messages(topics=["/diagnostics"]):
        for st in msgs.deserialize(bm.data, bm.typename).status:
            if st.name == "georeference":
                values = {kv.key: kv.value for kv in st.values}
                gaps.append((bm.log_time_ns, int(values["imu_gaps"])))
    t0 = BagReader(run / "output.mcap").time_span_ns()[0]
    assert all(n == 0 for t, n in gaps if t < t0 + 2.0e9), gaps
    assert gaps[-1][1] >= 1, gaps


def test_bag_loop_clock_jump_backwards(short_drive, tmp_path, clean_error):
    """The bag played twice with its own stamps (the clock jumps back by the bag length):
    motion_correction and temporal_fusion reset their buffers (counted), obstacle tracking
    resets, georeference rejects the repeated IMU/GNSS/odometry as time_backwards /
    too_old and keeps the first pass's trajectory, on which the repeated clouds (same
    stamps) land where they belong."""
    bag, counts = _faulty_bag(tmp_path, short_drive, "loop", lambda b, o: fb.loop(b, o))
    summary = _process(bag, tmp_path / "run")
    _check_accounting(summary, counts)
    nodes = summary["nodes"]
    assert nodes["motion_correction"]["summary"]["time_jumps"] >= 1
    assert nodes["temporal_fusion"]["summary"]["window_events"].get("time_jump", 0) >= 1
    assert nodes["obstacle_detection"]["summary"]["tracker_resets"] >= 1
    imu = nodes["georeference"]["inputs"]["imu/data"]
    n_imu = counts["/imu/data"] // 2
    assert imu["rejected_by_reason"].get("time_backwards", 0) + \
        imu["rejected_by_reason"].get("duplicate_stamp", 0) >= n_imu - 1
    assert nodes["georeference"]["inputs"]["points"]["used"] == counts["/points"]
    _not_worse(_georef_error(tmp_path / "run", short_drive), clean_error)


def test_out_of_order_and_duplicate_stamps(short_drive, tmp_path, clean_error):
    """Every 5th IMU/odometry/fix/cloud message swapped with the next one, every 6th
    written twice: the samples that arrive late or twice are rejected with a reason
    (time_backwards / duplicate_stamp / stamp_not_increasing / too_old), nothing else
    changes."""
    topics = ("/imu/data", "/points", "/odom", "/gnss/fix")
    bag, counts = _faulty_bag(tmp_path, short_drive, "reorder",
                              lambda b, o: fb.reorder(b, o, topics, every=5,
                                                      duplicate_every=6))
    summary = _process(bag, tmp_path / "run")
    _check_accounting(summary, counts)
    nodes = summary["nodes"]
    for name, topic in [("georeference", "imu/data"), ("motion_correction", "imu/data"),
                        ("motion_correction", "odom"), ("temporal_fusion", "odom")]:
        reasons = nodes[name]["inputs"][topic]["rejected_by_reason"]
        assert reasons and set(reasons) <= {"time_backwards", "duplicate_stamp",
                                            "stamp_not_increasing", "too_old"}, (name, reasons)
    _not_worse(_georef_error(tmp_path / "run", short_drive), clean_error)


def test_duplicate_cloud_not_mapped_twice(short_drive, tmp_path):
    """A cloud received twice (same header stamp) is registered once: the copy is
    rejected 'duplicate_stamp' by the first node that receives it (the runtime's check,
    fixed F8/F8b), so nothing downstream sees it."""
    bag, counts = _faulty_bag(tmp_path, short_drive, "dup",
                              lambda b, o: fb.reorder(b, o, ("/points",), every=10**9,
                                                      duplicate_every=4))
    process_bag(bag, tmp_path / "run", progress=False, report=False,
                nodes=["georeference", "map_building"])
    scans = json.loads((tmp_path / "run" / "map_scans.json").read_text())["scans"]
    stamps = [s["stamp_ns"] for s in scans]
    assert len(stamps) == len(set(stamps))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    c = summary["nodes"]["georeference"]["inputs"]["points"]
    n_dup = c["rejected_by_reason"].get("duplicate_stamp", 0)
    assert n_dup == counts["/points"] - len(set(_cloud_stamps(bag))) >= 1, c
    m = summary["nodes"]["map_building"]["inputs"]["points/georeferenced"]
    assert m["rejected_by_reason"].get("duplicate_stamp", 0) == 0 and \
        m["received"] <= c["used"], (c, m)


def _cloud_stamps(bag: Path) -> list[int]:
    from lidar_registration import msgs

    return [msgs.stamp_to_ns(m.message().header.stamp)
            for m in BagReader(bag).messages(["/points"])]


def test_lidar_stop_and_restart(short_drive, tmp_path, clean_error):
    """No cloud for 1 s, then the LiDAR resumes: temporal_fusion resets its window on
    the gap (window_events 'gap'), every cloud after the restart is processed by every
    node, map_building keeps registering."""
    bag, counts = _faulty_bag(tmp_path, short_drive, "lidar_stop",
                              lambda b, o: fb.drop(b, o, "/points", 1.8, 1.0))
    summary = _process(bag, tmp_path / "run")
    _check_accounting(summary, counts)
    nodes = summary["nodes"]
    assert nodes["temporal_fusion"]["summary"]["window_events"].get("gap", 0) >= 1
    for name in ("motion_correction", "obstacle_detection"):
        key = {"motion_correction": "points", "obstacle_detection": "points/fused"}[name]
        assert nodes[name]["inputs"][key]["used"] == counts["/points"], name
    scans = json.loads((tmp_path / "run" / "map_scans.json").read_text())["scans"]
    t0 = BagReader(short_drive).time_span_ns()[0]
    assert any(s["stamp_ns"] > t0 + 2.9e9 for s in scans), "no scan mapped after the restart"
    _not_worse(_georef_error(tmp_path / "run", short_drive), clean_error)


def test_gnss_outage_30s_dead_reckoning():
    """A 30 s GNSS outage on a synthetic 10 m/s drive (tactical-grade synthetic IMU and
    wheel speed): georeference dead-reckons (clouds keep being georeferenced), says so on
    /diagnostics (in_outage, outage_age_s, WARN 'GNSS outage'), its position sigma grows,
    and the first fix after the outage is used again (rejoin recorded)."""
    import hostile_harness as hh

    h = hh.Harness("georeference", duration_s=48.0, gnss_outage_s=(8.0, 38.0))
    h.warm_up()
    h.play_until(hh.T0_NS + int(7.5e9))
    h.node.publish_diagnostics()
    before = {kv.key: kv.value for kv in h.diag[-1].status[0].values}
    sig0 = float(before["position_sigma_m"])
    used0 = h.node.inputs.as_dict()["points"]["used"]
    h.play_until(hh.T0_NS + int(37.5e9))
    h.node.publish_diagnostics()
    st = [s for a in h.diag for s in a.status if s.name == "georeference"][-1]
    during = {kv.key: kv.value for kv in st.values}
    assert during["in_outage"] == "True" and float(during["outage_age_s"]) > 25.0
    assert st.level == 1 and "GNSS outage" in st.message
    assert float(during["position_sigma_m"]) > 3 * sig0
    used1 = h.node.inputs.as_dict()["points"]["used"]
    assert used1 - used0 >= 250  # ~10 Hz for 30 s: dead-reckoned, not dropped
    # the position error at the end of the outage is bounded (synthetic IMU, no noise)
    f = h.node.fusion
    i = int(np.searchsorted(h.sy.truth_t_ns, f.t_ns))
    lat, lon, hgt = h.node.enu.from_map(np.asarray(f.p, float)[None])
    p = np.asarray(h.enu.to_map(lat, lon, hgt), float).reshape(-1)[:3]
    err = float(np.linalg.norm(p[:2] - h.sy.truth_p[i, :2]))
    print(f"GNSS outage 30 s: horizontal error at its end {err:.2f} m, sigma "
          f"{during['position_sigma_m']} m")
    assert err < 3 * float(during["position_sigma_m"]) + 0.5, err
    h.play_until(hh.T0_NS + int(42e9))
    h.node.publish_diagnostics()
    st = [s for a in h.diag for s in a.status if s.name == "georeference"][-1]
    after = {kv.key: kv.value for kv in st.values}
    assert after["in_outage"] == "False", after
    assert "last_rejoin_jump_m" in after
    assert h.node.fusion.rejoin_jumps and h.node.fusion.outages
    acc = h.node.inputs.as_dict()
    assert acc["gnss/fix"]["rejected"] == 0, acc["gnss/fix"]
