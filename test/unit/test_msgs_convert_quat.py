"""Pose / transform messages built from a precomputed quaternion equal the per-pose ones."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_quaternion_norm_and_python_floats_as_before():
    """quat_to_rotation's norm (sqrt of the dot product) is np.linalg.norm's, bit for bit;
    poses and quaternions carry Python floats equal to the array values, whatever the
    quaternion's container (float64 array, float32 array, list)."""
    from lidar_registration.msgs.convert import (
        matrix_to_pose,
        quat_to_rotation,
        rotation_to_quat,
    )

    rng = np.random.default_rng(4)
    for q in rng.normal(size=(500, 4)) * rng.uniform(1e-3, 10, size=(500, 1)):
        m = msgs.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
        ref = Rotation.from_quat(q / np.linalg.norm(q)).as_quat()
        assert np.array_equal(quat_to_rotation(m).as_quat(), ref)
    with pytest.raises(ValueError):
        quat_to_rotation(msgs.Quaternion(x=0.0, y=0.0, z=0.0, w=0.0))
    with pytest.raises(ValueError):
        quat_to_rotation(msgs.Quaternion(x=float("nan"), y=0.0, z=0.0, w=1.0))
    q = Rotation.random(random_state=5).as_quat()
    for given in (q, q.astype(np.float32), list(q)):
        o = rotation_to_quat(None, given)
        vals = [o.x, o.y, o.z, o.w]
        assert all(type(v) is float for v in vals)
        assert vals == [float(v) for v in given]
    T = np.eye(4)
    T[:3, 3] = rng.normal(size=3) * 1e5
    p = matrix_to_pose(T, q).position
    assert [p.x, p.y, p.z] == [float(v) for v in T[:3, 3]]
    assert all(type(v) is float for v in (p.x, p.y, p.z))
