"""End to end: `process` over a simulated drive writes every product, accounts for every
input, is deterministic, and its report renders with its pictures."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lidar_registration.io.bags import BagReader
from lidar_registration.nodes import NODE_MODULES, node_class


def _available_nodes() -> list[str]:
    out = []
    for name in NODE_MODULES:
        try:
            node_class(name)
            out.append(name)
        except ImportError:
            pass
    return out


def test_summary_accounts_for_every_input(processed_run: Path, short_drive: Path) -> None:
    summary = json.loads((processed_run / "summary.json").read_text())
    bag_counts = {t: i.count for t, i in BagReader(short_drive).topics().items()}
    assert summary["replay"]["bag_messages"] == sum(bag_counts.values())
    for name, node in summary["nodes"].items():
        assert node["accounting_balanced"], name
        for topic, c in node["inputs"].items():
            assert c["received"] == c["used"] + c["rejected"] + c["pending"], (name, topic)
            # a node subscribed to a bag topic got every message of it
            if topic.lstrip("/") in {t.lstrip("/") for t in bag_counts} and topic != "/tf_static":
                assert c["received"] == bag_counts["/" + topic.lstrip("/")], (name, topic)
    assert set(summary["nodes"]) == set(_available_nodes())
    assert summary["software"]["version"]
    assert (processed_run / "params_effective.yaml").exists()
    # where the wall time went: every phase measured, none longer than the whole run
    phases = summary["replay"]["phases_s"]
    assert {"setup_s", "part_here_s", "report_s"} <= set(phases)
    assert all(0 <= v <= summary["replay"]["total_wall_s"] for v in phases.values())


def test_output_mcap_holds_inputs_and_outputs(processed_run: Path, short_drive: Path) -> None:
    out_topics = BagReader(processed_run / "output.mcap").topics()
    for topic, info in BagReader(short_drive).topics().items():
        assert out_topics[topic].count == info.count, topic
    if "georeference" in _available_nodes():
        assert out_topics["/points/georeferenced"].count > 0
        assert out_topics["/odometry/georeferenced"].count > 0
    assert out_topics["/diagnostics"].count > 0
    if "georeference" in _available_nodes():
        # offline smoothing publishes in finalize, backdated: logged at their own stamps
        for topic in ("/points/georeferenced", "/odometry/georeferenced", "/tf",
                      "/odometry/mapped"):
            msgs_ = list(BagReader(processed_run / "output.mcap").messages(topics=[topic]))
            if topic == "/tf":
                stamps = [m.message().transforms[0].header.stamp for m in msgs_]
            else:
                stamps = [m.message().header.stamp for m in msgs_]
            assert [m.log_time_ns for m in msgs_] == \
                [s.sec * 1_000_000_000 + s.nanosec for s in stamps], topic
    if "map_building" in _available_nodes():
        # the final map, keyframe path and planes (offline the clouds come after the last
        # timer: map_building's finalize publishes them)
        for topic in ("/map", "/map/path", "/map/planes", "/odometry/mapped"):
            assert out_topics[topic].count >= 1, topic
        last_map = list(BagReader(processed_run / "output.mcap").messages(topics=["/map"]))[-1]
        from lidar_registration.msgs import pointcloud2 as pc2

        assert len(pc2.read_points_numpy(last_map.message())) > 1000
    if "obstacle_detection" in _available_nodes():
        # the decimated deskewed and ground clouds are those of the recorded fused clouds
        decimated = ("/points/deskewed", "/points/fused", "/points/ground")
        times = {t: [m.log_time_ns for m in BagReader(processed_run / "output.mcap")
                     .messages(topics=[t])] for t in decimated}
        assert times["/points/ground"] and times["/points/ground"] == times["/points/fused"]
        assert times["/points/deskewed"] == times["/points/fused"]
        summary = json.loads((processed_run / "summary.json").read_text())
        skipped = summary["replay"]["not_recorded"]
        assert skipped["/points/ground"] == skipped["/points/fused"] > 0
        assert skipped["/points/deskewed"] == skipped["/points/fused"]
        if "georeference" in _available_nodes():  # the product: every cloud it used
            used = summary["nodes"]["georeference"]["inputs"]["points"]["used"]
            assert out_topics["/points/georeferenced"].count == used > 0


def _numbers(obj, out: list) -> None:
    """Every number in a decoded message, in order (clouds as their float coordinates)."""
    import dataclasses

    from lidar_registration.msgs import pointcloud2 as pc2

    if getattr(obj, "__msgtype__", "") == "sensor_msgs/msg/PointCloud2":
        out.extend(pc2.read_points_numpy(obj).ravel().tolist())
        return
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            _numbers(getattr(obj, f.name), out)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _numbers(v, out)
    elif isinstance(obj, np.ndarray):
        out.extend(np.asarray(obj, float).ravel().tolist())
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out.append(float(obj))


#: topics computed through open3d's parallel reductions: equal to round-off, not to the bit
_ROUNDOFF_TOPICS = {"/odometry/mapped", "/map/planes", "/map", "/map/path"}


def test_rerun_with_effective_config_reproduces(processed_run: Path, short_drive: Path,
                                                tmp_path: Path) -> None:
    from lidar_registration.offline import process_bag

    process_bag(short_drive, tmp_path, params_file=processed_run / "params_effective.yaml",
                progress=False, report=False)
    # topic by topic, in time order: the two parts of the graph record from two processes,
    # so messages of different topics with the same log time may come in either order
    a = sorted(BagReader(processed_run / "output.mcap").messages(),
               key=lambda m: (m.topic, m.log_time_ns))
    b = sorted(BagReader(tmp_path / "output.mcap").messages(),
               key=lambda m: (m.topic, m.log_time_ns))
    assert [(m.topic, m.log_time_ns) for m in a] == [(m.topic, m.log_time_ns) for m in b]
    for x, y in zip(a, b):
        if bytes(x.data) == bytes(y.data) or x.topic == "/diagnostics":
            continue  # diagnostics carry wall-clock timings
        assert x.topic in _ROUNDOFF_TOPICS, f"{x.topic} differs between identical runs"
        nx, ny = [], []
        _numbers(x.message(), nx)
        _numbers(y.message(), ny)
        np.testing.assert_allclose(nx, ny, rtol=1e-9, atol=1e-9, err_msg=x.topic)


def test_parts_in_two_processes_give_the_same_outputs(processed_run: Path, short_drive: Path,
                                                      tmp_path: Path) -> None:
    """jobs=2 (the default on two CPUs: the georeference -> map_building part here, the
    motion_correction -> temporal_fusion -> obstacle_detection part in a forked process)
    gives, topic by topic, the messages of jobs=1, and the same accounting."""
    from lidar_registration.offline import process_bag

    summary2 = json.loads((processed_run / "summary.json").read_text())
    one = process_bag(short_drive, tmp_path, progress=False, jobs=1)
    assert one["replay"]["processes"] == 1
    if len(_available_nodes()) == len(NODE_MODULES):
        assert summary2["replay"]["processes"] == 2
        assert summary2["replay"]["parts"] == [
            ["georeference", "map_building"],
            ["motion_correction", "temporal_fusion", "obstacle_detection"]]
    for name, node in one["nodes"].items():
        assert node["inputs"] == summary2["nodes"][name]["inputs"], name

    def by_topic(path: Path) -> dict[str, list]:
        out: dict[str, list] = {}
        for m in BagReader(path).messages():
            out.setdefault(m.topic, []).append(m)
        return out

    a, b = by_topic(tmp_path / "output.mcap"), by_topic(processed_run / "output.mcap")
    assert sorted(a) == sorted(b)
    for topic in a:
        assert [m.log_time_ns for m in a[topic]] == [m.log_time_ns for m in b[topic]], topic
        if topic == "/diagnostics":
            continue
        for x, y in zip(a[topic], b[topic]):
            if bytes(x.data) != bytes(y.data):
                assert topic in _ROUNDOFF_TOPICS, f"{topic} differs between jobs=1 and 2"
                nx, ny = [], []
                _numbers(x.message(), nx)
                _numbers(y.message(), ny)
                np.testing.assert_allclose(nx, ny, rtol=1e-9, atol=1e-9, err_msg=topic)
    assert not list(processed_run.glob(".part*")), "part files left behind"
    # the pictures of bit-identical inputs too (in one part, the obstacle tracks are drawn
    # when obstacle_detection has finalized, in two when its process has ended)
    for name in ("report_tracks.png", "report_gnss.png"):
        assert (tmp_path / name).read_bytes() == (processed_run / name).read_bytes(), name


def test_failed_part_is_rerun_in_process(short_drive: Path, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A second part whose process dies is run again in the process itself: every node's
    results and recording are still there, no part file is left behind."""
    import os

    from lidar_registration import offline

    def dying_child(*args, **kwargs) -> int:
        pid = os.fork()
        if pid == 0:
            os._exit(1)
        return pid

    monkeypatch.setattr(offline, "_part_in_child", dying_child)
    s = offline.process_bag(short_drive, tmp_path, progress=False, jobs=2)
    if len(_available_nodes()) == len(NODE_MODULES):
        assert s["replay"]["processes"] == 1 and len(s["replay"]["parts"]) == 2
    assert set(s["nodes"]) == set(_available_nodes())
    for node in s["nodes"].values():
        assert node["accounting_balanced"]
    topics = BagReader(tmp_path / "output.mcap").topics()
    if "obstacle_detection" in s["nodes"]:
        assert topics["/points/obstacles"].count > 0
    assert not list(tmp_path.glob(".part*"))
    # the report too, its pictures drawn once the part rerun here has ended
    assert (tmp_path / "report.html").exists()
    assert "report" in s["products"]["report"]


def test_graph_components_follow_topics() -> None:
    """Nodes linked by a topic stay together; LiDAR-only mapping (map_building fed by
    /points/deskewed) or an online georeference (live /tf) makes one part."""
    from lidar_registration.offline import _build_nodes, _Setup, graph_components
    from lidar_registration.runtime.replay import ReplayContext

    names = _available_nodes()
    if len(names) < len(NODE_MODULES):
        pytest.skip("not every node available")

    def parts(auto=None, remaps=None, overrides=None):
        ctx = ReplayContext()
        built, _ = _build_nodes(names, ctx, _Setup(None, auto or {}, remaps or {}, None,
                                                   overrides))
        return graph_components(ctx, built)

    assert parts() == [["georeference", "map_building"],
                       ["motion_correction", "temporal_fusion", "obstacle_detection"]]
    lidar_only = parts(auto={"map_building": {"input_mode": "sensor"}},
                       remaps={"map_building": {"points/georeferenced": "/points/deskewed"}})
    assert len(lidar_only) == 1
    online = parts(overrides={"georeference": {"offline_smoothing": False}})
    assert len(online) == 1  # its live /tf reaches every node's TF buffer


def test_report_has_pictures(processed_run: Path) -> None:
    from PIL import Image

    html = (processed_run / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', html)
    assert images, "no embedded pictures"
    for b64 in images:
        img = Image.open(io.BytesIO(base64.b64decode(b64)))
        arr = np.asarray(img.convert("L"))
        assert arr.shape[0] > 100 and arr.shape[1] > 100
        assert arr.std() > 5, "a blank picture"
    for png in processed_run.glob("report_*.png"):
        assert png.stat().st_size > 5000


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium not installed "
                    "(CI installs it: apt-get install chromium)")
def test_report_renders_in_headless_chromium(processed_run: Path, tmp_path: Path) -> None:
    from PIL import Image

    shot = tmp_path / "shot.png"
    cmd = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
           "--window-size=1100,3000", f"--screenshot={shot}",
           (processed_run / "report.html").resolve().as_uri()]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert img.shape[0] >= 2000
    # coloured pixels: the plots rendered (a text-only page is grey/black on white)
    saturation = img.max(axis=2) - img.min(axis=2)
    assert (saturation > 60).mean() > 0.01


_PICTURES = ["report_map.png", "report_tracks.png", "report_gnss.png", "report_quality.png",
             "report_timing.png"]


def _copy_run(processed_run: Path, run: Path, drop: tuple[str, ...] = ()) -> Path:
    """A copy of the run without its pictures (and without the files ``drop``)."""
    shutil.copytree(processed_run, run)
    for n in _PICTURES + list(drop):
        (run / n).unlink(missing_ok=True)
    return run


def _report_again(run: Path, **kwargs) -> dict[str, bytes]:
    """The report's pictures drawn again by write_report."""
    from lidar_registration.report import write_report

    write_report(run, **kwargs)
    return {n: (run / n).read_bytes() for n in _PICTURES if (run / n).exists()}


def test_report_pictures_same_wherever_drawn(processed_run: Path, tmp_path: Path) -> None:
    """The same PNGs drawn here (jobs=1), by the pictures' processes (jobs=2), and by
    ``process`` (whose processes draw each picture as soon as its inputs exist, from what
    the run keeps in memory)."""
    pics = {jobs: _report_again(_copy_run(processed_run, tmp_path / f"jobs{jobs}"), jobs=jobs)
            for jobs in (1, 2)}
    assert set(pics[1]) == set(_PICTURES)
    assert pics[1] == pics[2]
    assert pics[1] == {n: (processed_run / n).read_bytes() for n in _PICTURES}


def test_report_pictures_drawn_here_when_early_or_failed(processed_run: Path,
                                                        tmp_path: Path) -> None:
    """A map queued before the recording is written, for a run without trajectory products,
    is drawn again from the recording; a picture whose process failed is drawn here: the
    same PNGs as a report drawn in one process."""
    from lidar_registration.report import LATER, picture_inputs, start_pictures

    drop = ("trajectory.tum", "trajectory_mapped.tum")  # the map's tracks: from output.mcap
    want = _report_again(_copy_run(processed_run, tmp_path / "one", drop), jobs=1)
    pictures = start_pictures(_copy_run(processed_run, tmp_path / "two", drop), jobs=2)
    if pictures is None:
        pytest.skip("one CPU: no pictures' processes")
    early_map = picture_inputs("map", recorded=False)
    pictures.draw("map", *early_map)
    assert pictures.result("map") == LATER  # it needs the recording's odometry
    pictures.draw("map", *early_map)  # again: write_report finds it so
    pictures.draw("quality", "not a summary")  # fails in the pictures' process
    got = _report_again(tmp_path / "two", pictures=pictures)
    assert set(want) == set(_PICTURES)
    assert got == want


def test_report_series_kept_while_recording_equal_the_files(processed_run: Path) -> None:
    """``process`` hands the report the series topics' messages it kept while recording:
    the same series as read back from output.mcap, in whatever order they were kept."""
    from lidar_registration.report import SERIES_TOPICS, load_run_series

    kept = list(BagReader(processed_run / "output.mcap").messages(topics=SERIES_TOPICS))
    assert {m.topic for m in kept} >= {"/gnss/fix", "/diagnostics", "/odometry/georeferenced"}
    shuffled = sorted(kept, key=lambda m: (m.topic, -m.log_time_ns))  # not in time order
    a = load_run_series(processed_run)
    b = load_run_series(processed_run, messages=shuffled)
    assert a.keys() == b.keys()
    for key in a:
        if key == "diag":  # (values hold NaN: compared as text)
            assert repr(a[key]) == repr(b[key])
        else:
            np.testing.assert_array_equal(a[key], b[key])
    assert len(a["fix"]) and len(a["/odometry/georeferenced"])
    # the GNSS picture process drew from the kept messages is the one drawn from the file
    from lidar_registration.report import _plot_gnss

    drawn = _plot_gnss(a, processed_run.parent / "gnss_from_file.png")
    assert drawn.read_bytes() == (processed_run / "report_gnss.png").read_bytes()
