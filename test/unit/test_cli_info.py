"""``lidar-registration info BAG`` on the real recordings (checked against metadata.yaml)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
import yaml

from lidar_registration import cli


def _metadata(bag):
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"]: (t["topic_metadata"]["type"], t["message_count"])
              for t in doc["topics_with_message_count"]}
    return doc, topics


def test_info_json_on_the_real_recordings(capsys, husky_bag, vlp16_bag, vlp32_bag):
    for bag in (husky_bag, vlp16_bag, vlp32_bag):
        assert cli.main(["info", str(bag), "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        doc, topics = _metadata(bag)
        assert {t["name"]: (t["type"], t["count"]) for t in info["topics"]} == topics
        assert info["message_count"] == doc["message_count"]
        assert info["duration_s"] == pytest.approx(doc["duration"]["nanoseconds"] * 1e-9)
        assert info["start_ns"] == doc["starting_time"]["nanoseconds_since_epoch"]
    # rates of the Husky drive: IMU 30 Hz, odometry 10 Hz, GNSS 2.5 Hz
    cli.main(["info", str(husky_bag), "--json"])
    rates = {t["name"]: t["rate_hz"] for t in json.loads(capsys.readouterr().out)["topics"]}
    assert rates["/imu/data"] == pytest.approx(30, rel=0.05)
    assert rates["/odom"] == pytest.approx(10, rel=0.05)
    assert rates["/gnss/fix"] == pytest.approx(2.5, rel=0.1)


def test_info_table_as_a_subprocess(vlp32_bag):
    exe = shutil.which("lidar-registration")
    cmd = [exe] if exe else [sys.executable, "-m", "lidar_registration.cli"]
    proc = subprocess.run(cmd + ["info", str(vlp32_bag)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    _, topics = _metadata(vlp32_bag)
    (name, (typename, count)), = topics.items()
    line = next(ln for ln in out.splitlines() if ln.startswith(name))
    assert typename in line and line.split()[2] == str(count)
    assert "Duration:" in out and "Messages:" in out and "(mcap)" in out


def test_info_on_a_single_mcap_file(capsys, vlp16_bag):
    mcap_file = next(vlp16_bag.glob("*.mcap"))
    assert cli.main(["info", str(mcap_file), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["storage"] == "mcap" and info["topics"][0]["count"] == 4


def test_unknown_command_missing_and_broken_bags(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["no-such-command"])
    assert cli.main(["info", str(tmp_path / "absent.mcap")]) == 2
    assert "absent.mcap" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert cli.main(["info", str(junk)]) == 2
    assert "cannot read" in capsys.readouterr().err
