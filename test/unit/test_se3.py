"""SE(3) helpers and PoseTrajectory interpolation against independent references."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from lidar_registration import se3


def _random_traj(rng, n=40):
    stamps = np.cumsum(rng.integers(1_000_000, 8_000_000, n)).astype(np.int64) + 10**18
    rot = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.8)
    trans = rng.normal(size=(n, 3)) * 10
    return se3.PoseTrajectory(stamps, rot, trans)


def test_interpolate_matches_scipy_slerp_and_linear():
    rng = np.random.default_rng(0)
    traj = _random_traj(rng)
    q = rng.integers(traj.start_ns, traj.end_ns, 5000)
    rot, trans, valid = traj.interpolate(q)
    assert valid.all()
    ts = (traj.stamps_ns - traj.start_ns) * 1e-9
    ref = Slerp(ts, traj.rotations)((q - traj.start_ns) * 1e-9)
    assert np.max((ref.inv() * rot).magnitude()) < 1e-9
    ref_t = np.column_stack([np.interp(q - traj.start_ns, traj.stamps_ns - traj.start_ns,
                                       traj.translations[:, k])
                             for k in range(3)])
    np.testing.assert_allclose(trans, ref_t, atol=1e-9)


def test_interpolate_hits_samples_and_flags_outside():
    rng = np.random.default_rng(1)
    traj = _random_traj(rng, 10)
    rot, trans, valid = traj.interpolate(traj.stamps_ns)
    assert valid.all()
    assert np.max((traj.rotations.inv() * rot).magnitude()) < 1e-9
    np.testing.assert_allclose(trans, traj.translations, atol=1e-12)
    outside = np.array([traj.start_ns - 5, traj.end_ns + 5])
    rot, trans, valid = traj.interpolate(outside)
    assert not valid.any()
    np.testing.assert_allclose(trans, traj.translations[[0, -1]])


def test_single_sample_and_bad_input():
    traj = se3.PoseTrajectory([5], Rotation.from_rotvec([0, 0, 0.3]), [[1.0, 2.0, 3.0]])
    rot, trans, valid = traj.interpolate([5, 6])
    assert valid.tolist() == [True, False]
    np.testing.assert_allclose(trans, [[1, 2, 3], [1, 2, 3]])
    with pytest.raises(ValueError):
        se3.PoseTrajectory([2, 1], Rotation.identity(2), np.zeros((2, 3)))


def test_transform_points_equals_matrix_route():
    rng = np.random.default_rng(2)
    traj = _random_traj(rng)
    q = rng.integers(traj.start_ns, traj.end_ns, 300)
    p = rng.normal(size=(300, 3)) * 20
    T_bs = se3.make_T(Rotation.from_rotvec([0.01, -0.02, 0.5]), [0.5, 0.1, 1.0])
    got, valid = traj.transform_points(q, p, T_bs)
    T, _ = traj.interpolate_T(q)
    ref = np.einsum("nij,nj->ni", (T @ T_bs)[:, :3, :3], p) + (T @ T_bs)[:, :3, 3]
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_exp_log_roundtrip_and_fraction_apply():
    rng = np.random.default_rng(3)
    for _ in range(10):
        xi = np.concatenate([rng.normal(size=3) * 3, rng.normal(size=3) * 0.7])
        T = se3.se3_exp(xi)
        np.testing.assert_allclose(se3.se3_log(T), xi, atol=1e-9)
        f = rng.uniform(-1.5, 1.5, 200)
        p = rng.normal(size=(200, 3)) * 30
        ref = np.einsum("nij,nj->ni", se3.se3_fraction(T, f)[:, :3, :3], p) \
            + se3.se3_fraction(T, f)[:, :3, 3]
        np.testing.assert_allclose(se3.se3_fraction_apply(T, f, p), ref, atol=1e-9)
    # f = 1 gives M itself, f = 0 identity
    T = se3.se3_exp(np.array([1.0, 2.0, 0.5, 0.1, 0.2, 0.3]))
    np.testing.assert_allclose(se3.se3_fraction(T, np.array([1.0]))[0], T, atol=1e-12)
    np.testing.assert_allclose(se3.se3_fraction(T, np.array([0.0]))[0], np.eye(4), atol=1e-12)
    # pure translation: the fraction is linear
    T = se3.make_T(np.eye(3), [3.0, 0.0, 0.0])
    np.testing.assert_allclose(se3.se3_fraction_apply(T, [0.5], np.zeros((1, 3))),
                               [[1.5, 0, 0]], atol=1e-12)


def test_quat_helpers_match_scipy():
    rng = np.random.default_rng(4)
    a = Rotation.random(100, random_state=5)
    b = Rotation.random(100, random_state=6)
    prod = se3.quat_multiply(a.as_quat(), b.as_quat())
    assert np.max(((a * b).inv() * Rotation.from_quat(prod)).magnitude()) < 1e-12
    p = rng.normal(size=(100, 3))
    np.testing.assert_allclose(se3.quat_apply(a.as_quat(), p), a.apply(p), atol=1e-12)


def test_invert_and_angle():
    T = se3.make_T(Rotation.from_euler("z", 30, degrees=True), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(T @ se3.invert_T(T), np.eye(4), atol=1e-12)
    assert se3.rotation_angle_deg(T[:3, :3]) == pytest.approx(30.0)


def _random_T(rng):
    return se3.make_T(Rotation.from_rotvec(rng.normal(size=3)), rng.normal(size=3) * 3)


@pytest.mark.parametrize("order", ["sorted", "unsorted"])
def test_chain_T_equals_the_matrix_products(order):
    rng = np.random.default_rng(3)
    traj = _random_traj(rng)
    q = rng.integers(traj.start_ns - 5_000_000, traj.end_ns + 5_000_000, 4000)  # + clamped
    q = np.sort(q) if order == "sorted" else q
    L, R = _random_T(rng), _random_T(rng)
    T, _ = traj.interpolate_T(q)
    ref = (L @ T @ R)[:, :3, :4]
    out = traj.chain_T(q, L, R)
    assert out.shape == (len(q), 3, 4)
    np.testing.assert_allclose(out, ref, atol=1e-12)
    np.testing.assert_allclose(traj.chain_cols(q, L, R), ref.reshape(-1, 12).T, atol=1e-12)
    # identity factors, a second call (cached per-segment factors) and another pair
    np.testing.assert_allclose(traj.chain_T(q), T[:, :3, :4], atol=1e-12)
    np.testing.assert_allclose(traj.chain_T(q, L, R), ref, atol=1e-12)
    L2 = _random_T(rng)
    np.testing.assert_allclose(traj.chain_T(q, L2, R), (L2 @ T @ R)[:, :3, :4], atol=1e-12)


def test_chain_T_single_sample_and_empty():
    rng = np.random.default_rng(4)
    T0 = _random_T(rng)
    traj = se3.PoseTrajectory.from_matrices(np.array([10**18]), T0[None])
    L, R = _random_T(rng), _random_T(rng)
    out = traj.chain_T(np.array([10**18 - 5, 10**18, 10**18 + 7]), L, R)
    np.testing.assert_allclose(out, np.broadcast_to((L @ T0 @ R)[:3], (3, 3, 4)), atol=1e-12)
    assert traj.chain_T(np.zeros(0, np.int64), L, R).shape == (0, 3, 4)
    assert _random_traj(rng).chain_T(np.zeros(0, np.int64)).shape == (0, 3, 4)


def test_quat_to_matrix_and_quat_of_matrix_match_scipy():
    rot = Rotation.random(500, random_state=5)
    np.testing.assert_allclose(se3.quat_to_matrix(rot.as_quat()), rot.as_matrix(), atol=1e-15)
    # every branch of Shepperd's method, 180 degree turns included
    mats = list(rot.as_matrix()) + [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                    np.diag([-1.0, -1, 1])]
    for m in mats:
        q = se3._quat_of_matrix(m)
        ref = Rotation.from_matrix(m).as_quat()
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-15



def test_normalized_quat_and_batched_rotations_are_the_single_message_numbers():
    """se3.normalized_quat is convert.quat_to_rotation's normalisation; the batch
    rotations_of_unit_quats gives, per sample, pose_to_matrix's matrix and
    Rotation.from_matrix of it (bit for bit)."""
    from lidar_registration import msgs
    from lidar_registration.msgs import convert

    rng = np.random.default_rng(4)
    raw = rng.normal(size=(300, 4)) * rng.uniform(1e-3, 1e3, (300, 1))
    raw[::5, 3] = 0.0
    unit = np.array([se3.normalized_quat(q) for q in raw])
    R, rot = se3.rotations_of_unit_quats(unit)
    for k, q in enumerate(raw):
        m = msgs.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
        R_one = convert.quat_to_rotation(m).as_matrix()
        assert np.array_equal(R[k], R_one)
        T = np.eye(4)
        T[:3, :3] = R_one
        assert np.array_equal(rot[k].as_quat(), Rotation.from_matrix(T[:3, :3]).as_quat())
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 1]):
        with pytest.raises(ValueError):
            se3.normalized_quat(bad)


def test_pose_T_is_interpolate_T_at_one_stamp():
    rng = np.random.default_rng(8)
    traj = _random_traj(rng)
    for s in np.concatenate([rng.integers(traj.start_ns - 10**8, traj.end_ns + 10**8, 50),
                             traj.stamps_ns[:3]]):
        assert np.array_equal(traj.pose_T(int(s)), traj.interpolate_T(np.array([s]))[0][0])
