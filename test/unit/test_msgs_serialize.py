"""msgs.serialize's PointCloud2 path (one allocation) is byte-identical to rosbags'."""

from __future__ import annotations

import numpy as np

from lidar_registration import msgs
from lidar_registration.msgs import pointcloud2 as pc2


def _rosbags(m) -> bytes:
    return bytes(msgs.TYPESTORE.serialize_cdr(m, "sensor_msgs/msg/PointCloud2"))


def test_cloud_serialisation_equals_rosbags_on_random_layouts():
    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(0, 40))
        names = ["x", "y", "z", "i" * int(rng.integers(1, 9))][:int(rng.integers(1, 5))]
        dt = np.dtype({"names": names,
                       "formats": [str(rng.choice(["<f4", "<f8", "<u2", "u1", "<i4"]))
                                   for _ in names]})
        arr = np.zeros((int(rng.integers(1, 3)), n), dt)
        raw = arr.reshape(-1).view(np.uint8)
        raw[...] = rng.integers(0, 255, raw.size, dtype=np.uint8)
        header = msgs.make_header(int(rng.integers(0, 2**60)), "f" * int(rng.integers(0, 9)))
        m = pc2.create_cloud_from_array(header, arr, is_dense=bool(rng.integers(0, 2)))
        assert msgs._serialize_cloud(m) is not None
        assert msgs.serialize(m) == _rosbags(m)
        back = msgs.deserialize(msgs.serialize(m), "sensor_msgs/msg/PointCloud2")
        assert msgs.serialize(back) == _rosbags(m)  # data a view of the buffer


def test_cloud_with_other_data_takes_the_general_path():
    arr = np.zeros(5, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    m = pc2.create_cloud_from_array(msgs.make_header(5, "l"), arr)
    m.data = np.zeros(120, np.uint8)[::2]  # not contiguous
    assert msgs._serialize_cloud(m) is None
    assert msgs.serialize(m) == _rosbags(m)
    m.data = np.zeros(15, np.uint32)  # not bytes
    assert msgs._serialize_cloud(m) is None
