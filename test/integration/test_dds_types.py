"""DDS backend pieces that need no second process: ROS 2 names, the generated DDS types
(checked against cyclonedds' own serializer, independent of rosbags), the QoS mapping, and
the shipped Cyclone config (loopback only)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from dds_support import REPO_DIR, make_cloud  # noqa: E402

from lidar_registration import msgs  # noqa: E402
from lidar_registration.msgs.convert import make_odometry  # noqa: E402
from lidar_registration.runtime import QoS, dds  # noqa: E402


def _to_idl(value, typename: str):
    """A rosbags message as an instance of the generated IdlStruct (field by field)."""
    cls = dds.idl_type(typename)
    _consts, fields = msgs.TYPESTORE.fielddefs[typename]
    kwargs = {}
    for name, (kind, detail) in fields:
        v = getattr(value, name)
        if kind == 2:  # nested message
            kwargs[name] = _to_idl(v, detail)
        elif kind in (3, 4) and detail[0][0] == 2:  # array / sequence of messages
            kwargs[name] = [_to_idl(x, detail[0][1]) for x in v]
        elif isinstance(v, np.ndarray):
            kwargs[name] = v.tolist()
        else:
            kwargs[name] = v
    return cls(**kwargs)


def test_names():
    assert dds.dds_topic_name("/points/georeferenced") == "rt/points/georeferenced"
    assert dds.dds_type_name("sensor_msgs/msg/PointCloud2") == \
        "sensor_msgs::msg::dds_::PointCloud2_"
    with pytest.raises(ValueError):
        dds.dds_topic_name("points")
    with pytest.raises(ValueError):
        dds.idl_type("no_pkg/msg/Nothing")


@pytest.mark.parametrize("typename", ["sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry",
                                      "sensor_msgs/msg/Imu", "tf2_msgs/msg/TFMessage",
                                      "rmw_dds_common/msg/ParticipantEntitiesInfo"])
def test_generated_types_serialize_like_the_message_model(typename):
    T = np.eye(4)
    T[:3, 3] = [1.5, -2.0, 0.25]
    samples = {
        "sensor_msgs/msg/PointCloud2": make_cloud(3, 50),
        "nav_msgs/msg/Odometry": make_odometry(T, 123_456_789, "map", "base_link"),
        "sensor_msgs/msg/Imu": msgs.get_type("sensor_msgs/msg/Imu")(
            header=msgs.make_header(5, "imu"),
            orientation=msgs.get_type("geometry_msgs/msg/Quaternion")(x=0, y=0, z=0.1, w=1),
            orientation_covariance=np.arange(9, dtype=float),
            angular_velocity=msgs.get_type("geometry_msgs/msg/Vector3")(x=1, y=2, z=3),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=msgs.get_type("geometry_msgs/msg/Vector3")(x=0, y=0, z=9.8),
            linear_acceleration_covariance=np.ones(9)),
        "tf2_msgs/msg/TFMessage": msgs.get_type("tf2_msgs/msg/TFMessage")(transforms=[
            msgs.convert.make_transform_stamped(T, "map", "base_link", 77)]),
        "rmw_dds_common/msg/ParticipantEntitiesInfo": msgs.get_type(
            "rmw_dds_common/msg/ParticipantEntitiesInfo")(
            gid=msgs.get_type("rmw_dds_common/msg/Gid")(data=np.arange(16, dtype=np.uint8)),
            node_entities_info_seq=[msgs.get_type("rmw_dds_common/msg/NodeEntitiesInfo")(
                node_namespace="/", node_name="georeference",
                reader_gid_seq=[msgs.get_type("rmw_dds_common/msg/Gid")(
                    data=np.full(16, 7, dtype=np.uint8))], writer_gid_seq=[])]),
    }
    msg = samples[typename]
    ours = msgs.serialize(msg, typename)
    theirs = _to_idl(msg, typename).serialize()
    assert theirs[:4] == b"\x00\x01\x00\x00"  # XCDR1 little endian, as rmw
    assert theirs == ours
    back = dds.idl_type(typename).deserialize(ours)  # cyclonedds parses our bytes
    assert back.serialize() == ours


def test_qos_mapping_follows_rmw():
    from cyclonedds.qos import Policy

    q = dds._dds_qos(QoS.sensor_data(), b"typehash=x;", writer=True)
    assert q[Policy.Reliability] == Policy.Reliability.BestEffort
    assert q[Policy.History] == Policy.History.KeepLast(depth=5)
    assert q[Policy.Durability] == Policy.Durability.Volatile
    assert q[Policy.WriterDataLifecycle] == Policy.WriterDataLifecycle(autodispose=False)
    q = dds._dds_qos(QoS.transient_local(), None, writer=False)
    assert q[Policy.Reliability] == Policy.Reliability.Reliable(
        max_blocking_time=0x7FFFFFFFFFFFFFFF)
    assert q[Policy.Durability] == Policy.Durability.TransientLocal
    assert q[Policy.History] == Policy.History.KeepLast(depth=1)
    assert q[Policy.Liveliness] == Policy.Liveliness.Automatic(
        lease_duration=0x7FFFFFFFFFFFFFFF)


def test_shipped_config_is_loopback_only():
    """The default config must never put DDS traffic on a real interface."""
    ns = {"c": "https://cdds.io/config"}
    root = ET.parse(REPO_DIR / "config" / "cyclonedds.xml").getroot()
    ifaces = root.findall(".//c:Interfaces/c:NetworkInterface", ns)
    assert [i.get("name") for i in ifaces] == ["lo"]
    assert root.find(".//c:General/c:AllowMulticast", ns).text.strip() == "false"
    peers = [p.get("address") for p in root.findall(".//c:Discovery/c:Peers/c:Peer", ns)]
    assert peers == ["127.0.0.1"]
    buf = root.find(".//c:Internal/c:SocketReceiveBufferSize", ns).get("min")
    assert buf.upper().endswith("MB") and float(buf[:-2]) >= 4
    assert dds.default_config() is not None  # used when CYCLONEDDS_URI is unset
