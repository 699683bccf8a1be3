"""Test helper: the matrix ``msgs.convert.pose_to_matrix`` makes of a Pose message."""

from __future__ import annotations

import numpy as np


def pose_msg_matrix(q, p) -> np.ndarray:
    """msgs.convert.pose_to_matrix of a Pose with orientation ``q`` (x, y, z, w) and
    position ``p``."""
    from lidar_registration import msgs
    from lidar_registration.msgs import convert

    pose = msgs.Pose(position=msgs.Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                     orientation=msgs.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                 w=float(q[3])))
    return convert.pose_to_matrix(pose)
