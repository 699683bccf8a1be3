"""Pose / transform messages built from a precomputed quaternion equal the per-pose ones."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_registration import msgs
from lidar_registration.msgs.convert import make_odometry, make_transform_stamped


def test_precomputed_quaternions_give_the_same_messages():
    R = Rotation.random(50, random_state=3)
    quats = Rotation.from_matrix(R.as_matrix()).as_quat()  # the whole trajectory, one call
    for k, M in enumerate(R.as_matrix()):
        T = np.eye(4)
        T[:3, :3] = M
        T[:3, 3] = [k, -k, 0.5 * k]
        cov = np.eye(6) * k
        a = make_odometry(T, k, "map", "base_link", cov, quat_xyzw=quats[k])
        b = make_odometry(T, k, "map", "base_link", cov)
        assert msgs.serialize(a) == msgs.serialize(b)  # the same CDR bytes
        a = make_transform_stamped(T, "map", "base_link", k, quats[k])
        b = make_transform_stamped(T, "map", "base_link", k)
        assert msgs.serialize(a) == msgs.serialize(b)
