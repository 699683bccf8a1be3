"""`process` on incomplete or unusual bags: extra unknown topics, missing optional inputs,
LiDAR only. Each still processes, and the summary says what was skipped."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.io.bags import BagReader, McapWriter
from lidar_registration.offline import process_bag

CUSTOM_MSGDEF = "int32 level\nstring note\n"


def _copy(src: Path, dst: Path, drop: set[str] = frozenset(), extra: bool = False) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    out = dst / "drive.mcap"
    with McapWriter(out) as w:
        for i, bm in enumerate(BagReader(src).messages()):
            if bm.topic in drop:
                continue
            w.write_raw(bm.topic, bm.typename, bm.data, bm.log_time_ns)
            if extra and i % 50 == 0:
                w.write("/chatter", msgs.String(data=f"hello {i}"), bm.log_time_ns)
    if extra:
        # a type our typestore does not know, with its schema: must be listed, not fatal
        from mcap.writer import Writer

        extra_path = dst / "custom.mcap"
        with open(extra_path, "wb") as fh:
            wr = Writer(fh)
            wr.start(profile="ros2")
            sid = wr.register_schema("my_pkg/msg/Status", "ros2msg", CUSTOM_MSGDEF.encode())
            cid = wr.register_channel("/my_status", "cdr", sid)
            t0 = next(iter(BagReader(src).messages())).log_time_ns
            payload = bytes([0, 1, 0, 0]) + np.int32(3).tobytes() + np.uint32(3).tobytes() \
                + b"ok\x00"
            for k in range(5):
                wr.add_message(cid, log_time=t0 + k * 10**8, data=payload,
                               publish_time=t0 + k * 10**8)
            wr.finish()
    return dst


@pytest.fixture(scope="module")
def variants(short_drive: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("variants")
    return {
        "extra_topics": _copy(short_drive, base / "extra", extra=True),
        "no_odom_no_vel": _copy(short_drive, base / "noodom", drop={"/odom", "/gnss/vel"}),
        "lidar_only": _copy(short_drive, base / "lidar", drop={"/odom", "/gnss/vel",
                                                              "/gnss/fix", "/imu/data"}),
    }


def _run(bag: Path, out: Path) -> dict:
    process_bag(bag, out, progress=False, report=False)
    return json.loads((out / "summary.json").read_text())


def test_extra_unknown_topics_are_listed(variants: dict[str, Path], tmp_path: Path) -> None:
    s = _run(variants["extra_topics"], tmp_path)
    assert "/chatter" in s["skipped"]["ignored_topics"]
    assert "/my_status" in s["skipped"]["ignored_topics"]
    assert s["nodes"]["georeference"]["inputs"]["points"]["used"] > 0


def test_missing_optional_inputs(variants: dict[str, Path], tmp_path: Path) -> None:
    s = _run(variants["no_odom_no_vel"], tmp_path)
    assert {"/odom", "/gnss/vel"} <= set(s["skipped"]["missing_inputs"])
    geo = s["nodes"]["georeference"]["inputs"]
    assert geo["points"]["used"] > 0 and "odom" not in geo
    assert (tmp_path / "map.ply").exists()
    for node in s["nodes"].values():
        assert node["accounting_balanced"]


def test_lidar_only(variants: dict[str, Path], tmp_path: Path) -> None:
    s = _run(variants["lidar_only"], tmp_path)
    assert s["modes"]["lidar_only"] is True
    assert {"/imu/data", "/gnss/fix"} <= set(s["skipped"]["missing_inputs"])
    # georeference cannot work without GNSS/INS: every cloud rejected, with a reason
    geo = s["nodes"]["georeference"]["inputs"]["points"]
    assert geo["used"] == 0 and geo["rejected"] + geo["pending"] == geo["received"] > 0
    # the map is LiDAR odometry on the deskewed clouds
    mb = s["nodes"]["map_building"]["inputs"]
    assert mb["points/georeferenced"]["used"] > 0
    assert (tmp_path / "map.ply").exists()
    for node in s["nodes"].values():
        assert node["accounting_balanced"]


def test_calibration_goes_to_every_node_that_declares_it(short_drive: Path,
                                                          tmp_path: Path) -> None:
    import yaml

    cal = yaml.safe_load((short_drive / "truth" / "calibration_true.yaml").read_text())
    process_bag(short_drive, tmp_path, progress=False, report=False, calibration=cal,
                nodes=["georeference", "motion_correction", "temporal_fusion"])
    eff = json.loads((tmp_path / "summary.json").read_text())["effective_parameters"]
    off = cal["lidar_clock_offset_s"]
    assert eff["georeference"]["calibration.lidar_clock_offset_s"] == pytest.approx(off)
    assert eff["motion_correction"]["lidar_clock_offset_s"] == pytest.approx(off)
    assert eff["temporal_fusion"]["odom_scale"] == pytest.approx(cal["odom_scale"])
