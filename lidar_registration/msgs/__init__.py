"""The one message model of the package: rosbags' ROS 2 Jazzy typestore.

Message objects are the rosbags dataclasses of ``Stores.ROS2_JAZZY`` (the Jazzy
definitions, with their RIHS01 type hashes). They are serialised as plain
little-endian CDR with the 4-byte encapsulation header, which is byte-identical
to what rclpy, rmw_cyclonedds and mcap-ros2-support produce, so live DDS, the
rclpy backend and bag files all share this model.

Common types are attributes: ``msgs.PointCloud2``, ``msgs.Header``, ``msgs.Imu``...
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

__all__ = [
    "TYPESTORE",
    "get_type",
    "typename_of",
    "serialize",
    "deserialize",
    "type_hash",
    "msgdef",
    "stamp_to_ns",
    "ns_to_stamp",
    "make_header",
    "SHORT_NAMES",
]

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

#: short attribute name -> full ROS 2 type name
SHORT_NAMES: dict[str, str] = {
    "Time": "builtin_interfaces/msg/Time",
    "Duration": "builtin_interfaces/msg/Duration",
    "Header": "std_msgs/msg/Header",
    "ColorRGBA": "std_msgs/msg/ColorRGBA",
    "String": "std_msgs/msg/String",
    "Empty": "std_msgs/msg/Empty",
    "Bool": "std_msgs/msg/Bool",
    "PointCloud2": "sensor_msgs/msg/PointCloud2",
    "PointField": "sensor_msgs/msg/PointField",
    "Imu": "sensor_msgs/msg/Imu",
    "NavSatFix": "sensor_msgs/msg/NavSatFix",
    "NavSatStatus": "sensor_msgs/msg/NavSatStatus",
    "Point": "geometry_msgs/msg/Point",
    "Point32": "geometry_msgs/msg/Point32",
    "Vector3": "geometry_msgs/msg/Vector3",
    "Quaternion": "geometry_msgs/msg/Quaternion",
    "Pose": "geometry_msgs/msg/Pose",
    "PoseStamped": "geometry_msgs/msg/PoseStamped",
    "PoseWithCovariance": "geometry_msgs/msg/PoseWithCovariance",
    "Twist": "geometry_msgs/msg/Twist",
    "TwistWithCovariance": "geometry_msgs/msg/TwistWithCovariance",
    "TwistWithCovarianceStamped": "geometry_msgs/msg/TwistWithCovarianceStamped",
    "Transform": "geometry_msgs/msg/Transform",
    "TransformStamped": "geometry_msgs/msg/TransformStamped",
    "TFMessage": "tf2_msgs/msg/TFMessage",
    "Odometry": "nav_msgs/msg/Odometry",
    "Path": "nav_msgs/msg/Path",
    "OccupancyGrid": "nav_msgs/msg/OccupancyGrid",
    "MapMetaData": "nav_msgs/msg/MapMetaData",
    "Marker": "visualization_msgs/msg/Marker",
    "MarkerArray": "visualization_msgs/msg/MarkerArray",
    "DiagnosticArray": "diagnostic_msgs/msg/DiagnosticArray",
    "DiagnosticStatus": "diagnostic_msgs/msg/DiagnosticStatus",
    "KeyValue": "diagnostic_msgs/msg/KeyValue",
    "Clock": "rosgraph_msgs/msg/Clock",
}


def get_type(typename: str) -> type:
    """The message class for a full ROS 2 type name (``pkg/msg/Type``)."""
    try:
        return TYPESTORE.types[typename]
    except KeyError:
        raise KeyError(f"unknown message type {typename!r}") from None


def __getattr__(name: str) -> Any:
    if name in SHORT_NAMES:
        return TYPESTORE.types[SHORT_NAMES[name]]
    raise AttributeError(f"module 'lidar_registration.msgs' has no attribute {name!r}")


def typename_of(msg: Any) -> str:
    """Full type name of a message object."""
    return msg.__msgtype__


_POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


def serialize(msg: Any, typename: str | None = None) -> bytes:
    """CDR bytes (with encapsulation header) of a message."""
    typename = typename or msg.__msgtype__
    if typename == _POINTCLOUD2:
        out = _serialize_cloud(msg)
        if out is not None:
            return out
    return bytes(TYPESTORE.serialize_cdr(msg, typename))


def _serialize_cloud(msg: Any) -> bytes | None:
    """A PointCloud2's CDR written once into the returned bytes: the message without its
    point data through rosbags (small), the data spliced in before the last field. The
    rosbags path builds the whole message in a buffer and copies it into bytes: two
    allocations of the cloud's size, whose page faults cost more than the copies (~0.5 ms
    a 1 MB cloud). None when the data is not a contiguous uint8 array (the caller then
    takes the general path); byte-identical to it (tested)."""
    data = msg.data
    if not (isinstance(data, np.ndarray) and data.dtype == np.uint8 and data.ndim == 1
            and data.flags.c_contiguous):
        return None
    head = TYPESTORE.serialize_cdr(type(msg)(
        header=msg.header, height=msg.height, width=msg.width, fields=msg.fields,
        is_bigendian=msg.is_bigendian, point_step=msg.point_step, row_step=msg.row_step,
        data=_EMPTY_U8, is_dense=msg.is_dense), _POINTCLOUD2)
    # the empty data: its uint32 length (aligned, last before is_dense), then is_dense
    return b"".join((head[:-5], len(data).to_bytes(4, "little"), data, head[-1:]))


_EMPTY_U8 = np.zeros(0, np.uint8)


def deserialize(data: bytes | memoryview, typename: str) -> Any:
    """Message object from CDR bytes. Arrays of primitives come back as numpy views."""
    return TYPESTORE.deserialize_cdr(data, typename)


@cache
def type_hash(typename: str) -> str:
    """RIHS01 type hash of a Jazzy type (``RIHS01_<64 hex>``)."""
    return TYPESTORE.hash_rihs01(typename)


@cache
def msgdef(typename: str) -> str:
    """Full concatenated ``ros2msg`` definition, as rosbag2 / Foxglove expect."""
    return TYPESTORE.generate_msgdef(typename, ros_version=2)[0]


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Any:
    """int nanoseconds -> builtin_interfaces/Time (negative times floor correctly)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return TYPESTORE.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str) -> Any:
    """std_msgs/Header."""
    return TYPESTORE.types["std_msgs/msg/Header"](stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)
