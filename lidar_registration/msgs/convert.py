"""Geometry message <-> numpy conversions (4x4 transforms, poses, odometry, TF)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import msgs

__all__ = [
    "quat_to_rotation",
    "rotation_to_quat",
    "transform_to_matrix",
    "matrix_to_transform",
    "pose_to_matrix",
    "matrix_to_pose",
    "make_transform_stamped",
    "make_tf_message",
    "make_odometry",
    "vector3",
]


def quat_to_rotation(q: Any) -> Rotation:
    """geometry_msgs/Quaternion -> scipy Rotation (raises ValueError on a zero quaternion)."""
    arr = np.array([q.x, q.y, q.z, q.w], dtype=float)
    norm = math.sqrt(arr.dot(arr))  # what np.linalg.norm computes, without its dispatch
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError("quaternion is zero or not finite")
    return Rotation.from_quat(arr / norm)


def rotation_to_quat(rotation: Rotation | np.ndarray, quat_xyzw: np.ndarray | None = None
                     ) -> Any:
    """scipy Rotation or 3x3 matrix -> geometry_msgs/Quaternion. ``quat_xyzw``: the same
    rotation's quaternion, already computed (e.g. for a whole trajectory by one
    ``Rotation.from_matrix``, ~100x cheaper per pose than one call per pose)."""
    if quat_xyzw is None:
        rot = rotation if isinstance(rotation, Rotation) else Rotation.from_matrix(rotation)
        quat_xyzw = rot.as_quat()
    if isinstance(quat_xyzw, np.ndarray) and quat_xyzw.dtype == np.float64:
        x, y, z, w = quat_xyzw.tolist()  # Python floats: the same values, fewer calls
        return msgs.Quaternion(x=x, y=y, z=z, w=w)
    x, y, z, w = quat_xyzw
    return msgs.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def vector3(v: np.ndarray) -> Any:
    return msgs.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _matrix(q: Any, p: Any) -> np.ndarray:
    """4x4 from a geometry_msgs quaternion and a point/vector with x, y, z."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(q).as_matrix()
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def transform_to_matrix(tf: Any) -> np.ndarray:
    """geometry_msgs/Transform -> 4x4 ``T_parent_child``."""
    return _matrix(tf.rotation, tf.translation)


def matrix_to_transform(T: np.ndarray, quat_xyzw: np.ndarray | None = None) -> Any:
    """4x4 -> geometry_msgs/Transform (``quat_xyzw``: see :func:`rotation_to_quat`)."""
    T = np.asarray(T, dtype=float)
    return msgs.Transform(translation=vector3(T[:3, 3]),
                          rotation=rotation_to_quat(T[:3, :3], quat_xyzw))


def pose_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4."""
    return _matrix(pose.orientation, pose.position)


def matrix_to_pose(T: np.ndarray, quat_xyzw: np.ndarray | None = None) -> Any:
    """4x4 -> geometry_msgs/Pose (``quat_xyzw``: see :func:`rotation_to_quat`)."""
    T = np.asarray(T, dtype=float)
    x, y, z = T[:3, 3].tolist()
    return msgs.Pose(
        position=msgs.Point(x=x, y=y, z=z),
        orientation=rotation_to_quat(T[:3, :3], quat_xyzw),
    )


def make_transform_stamped(T_parent_child: np.ndarray, parent: str, child: str,
                           stamp_ns: int, quat_xyzw: np.ndarray | None = None) -> Any:
    """geometry_msgs/TransformStamped from ``T_parent_child`` (``quat_xyzw``: its
    rotation's quaternion if already known, see :func:`rotation_to_quat`)."""
    return msgs.TransformStamped(
        header=msgs.make_header(stamp_ns, parent),
        child_frame_id=child,
        transform=matrix_to_transform(T_parent_child, quat_xyzw),
    )


def make_tf_message(transforms: list[Any]) -> Any:
    """tf2_msgs/TFMessage."""
    return msgs.TFMessage(transforms=list(transforms))


def make_odometry(T_frame_child: np.ndarray, stamp_ns: int, frame_id: str, child_frame_id: str,
                  pose_cov6: np.ndarray | None = None,
                  twist_linear: np.ndarray | None = None,
                  twist_angular: np.ndarray | None = None,
                  twist_cov6: np.ndarray | None = None,
                  quat_xyzw: np.ndarray | None = None) -> Any:
    """nav_msgs/Odometry. Covariances are 6x6 (x y z rot_x rot_y rot_z), row-major;
    ``quat_xyzw``: the pose's quaternion if already known (see :func:`rotation_to_quat`)."""
    pose_cov = np.zeros(36) if pose_cov6 is None else np.asarray(pose_cov6, float).reshape(36)
    twist_cov = np.zeros(36) if twist_cov6 is None else np.asarray(twist_cov6, float).reshape(36)
    lin = np.zeros(3) if twist_linear is None else np.asarray(twist_linear, float)
    ang = np.zeros(3) if twist_angular is None else np.asarray(twist_angular, float)
    return msgs.Odometry(
        header=msgs.make_header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=msgs.PoseWithCovariance(pose=matrix_to_pose(T_frame_child, quat_xyzw),
                                     covariance=pose_cov),
        twist=msgs.TwistWithCovariance(
            twist=msgs.Twist(linear=vector3(lin), angular=vector3(ang)), covariance=twist_cov),
    )
