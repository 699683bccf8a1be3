"""The two real driver layouts recorded in ``../shared/data``: decode, times, round trip."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_registration import msgs
from lidar_registration.io.bags import BagReader
from lidar_registration.msgs import pointcloud2 as pc

CLOUD = "sensor_msgs/msg/PointCloud2"


def _clouds(bag):
    reader = BagReader(bag)
    topics = reader.topics_of_type(CLOUD)
    assert len(topics) == 1
    return [m.message() for m in reader.messages(topics=topics)]


@pytest.fixture(scope="module")
def vlp16_clouds(vlp16_bag):
    return _clouds(vlp16_bag)


@pytest.fixture(scope="module")
def vlp32_clouds(vlp32_bag):
    return _clouds(vlp32_bag)


def test_vlp16_velodyne_driver_layout(vlp16_clouds):
    assert len(vlp16_clouds) == 4
    for cloud in vlp16_clouds:
        assert cloud.header.frame_id == "velodyne"
        assert cloud.point_step == 22 and cloud.height == 1
        arr = pc.read_points(cloud)
        assert np.shares_memory(arr, cloud.data)  # zero-copy on a real, unaligned layout
        assert arr.dtype.names == ("x", "y", "z", "intensity", "ring", "time")
        assert len(arr) == cloud.width > 10_000
        # VLP-16: 16 rings, indoor ranges of a few metres up to the walls
        rings = set(np.unique(arr["ring"]).tolist())
        assert rings <= set(range(16)) and len(rings) >= 14
        xyz, mask = pc.read_xyz(cloud)
        r = np.linalg.norm(xyz, axis=1)
        assert mask.sum() == len(xyz) > 0
        assert 0.3 < np.median(r) < 30 and r.max() < 130
        # rings are elevation angles -15..15 deg (2 deg spacing on a VLP-16)
        elev = np.degrees(np.arcsin(xyz[:, 2] / np.maximum(r, 1e-9)))
        assert elev.min() > -16.5 and elev.max() < 16.5
        # the time field: float32 seconds relative to the header, which is stamped at
        # the END of the sweep here (values ~ -0.0995 .. 0)
        times = pc.point_stamps_ns(cloud)
        assert times.source == "field:time" and times.convention == "relative"
        header_ns = msgs.stamp_to_ns(cloud.header.stamp)
        rel_s = (times.stamps_ns - header_ns) * 1e-9
        assert rel_s.min() < -0.09 and rel_s.max() < 0.005
        assert 0.09 < rel_s.max() - rel_s.min() < 0.11  # one 10 Hz revolution
        np.testing.assert_allclose(rel_s, arr["time"].astype(np.float64), atol=2e-9)


def test_vlp16_consecutive_sweeps_tile_time(vlp16_clouds):
    """Sweep k's first point follows sweep k-1's last (the header is the sweep end)."""
    spans = []
    for cloud in vlp16_clouds:
        stamps = pc.point_stamps_ns(cloud).stamps_ns
        spans.append((stamps.min(), stamps.max()))
    for (_, end_a), (start_b, _) in zip(spans, spans[1:]):
        assert abs((start_b - end_a) * 1e-9) < 0.005


def test_vlp32_autoware_layout(vlp32_clouds):
    assert len(vlp32_clouds) == 5
    for cloud in vlp32_clouds:
        assert cloud.header.frame_id == "lidar_front" and cloud.point_step == 32
        arr = pc.read_points(cloud)
        assert np.shares_memory(arr, cloud.data)
        assert arr.dtype["intensity"] == np.uint8 and arr.dtype["time_stamp"] == np.uint32
        assert arr.dtype["channel"] == np.uint16
        assert set(np.unique(arr["channel"]).tolist()) <= set(range(32))
        assert len(np.unique(arr["channel"])) >= 30
        xyz, mask = pc.read_xyz(cloud)
        assert mask.all()
        # the layout's own distance field agrees with |xyz|
        np.testing.assert_allclose(np.linalg.norm(xyz, axis=1), arr["distance"],
                                   rtol=1e-4, atol=1e-3)
        times = pc.point_stamps_ns(cloud)
        assert times.source == "field:time_stamp" and times.convention == "relative"
        header_ns = msgs.stamp_to_ns(cloud.header.stamp)
        rel = times.stamps_ns - header_ns
        np.testing.assert_array_equal(rel, arr["time_stamp"].astype(np.int64))
        assert rel.min() >= 0 and 0.02 < rel.max() * 1e-9 < 0.11


@pytest.mark.parametrize("which", ["vlp16", "vlp32"])
def test_real_clouds_reencode_byte_identical(which, vlp16_clouds, vlp32_clouds):
    clouds = vlp16_clouds if which == "vlp16" else vlp32_clouds
    cloud = clouds[0]
    original = msgs.serialize(cloud)
    arr = pc.read_points(cloud)
    rebuilt = pc.create_cloud_from_array(cloud.header, arr, is_dense=bool(cloud.is_dense))
    assert msgs.serialize(rebuilt) == original
