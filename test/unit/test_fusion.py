"""Temporal fusion against exact synthetic ground truth."""

import numpy as np
import pytest
from pose_msgs import pose_msg_matrix

from lidar_registration import fusion, se3
from lidar_registration import motion_synthetic as ms

T0 = 1_700_000_000_000_000_000
DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                  "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})


def _clouds(n_clouds=8, period_ns=100_000_000, v=(12.0, 0.3, 0.0), w_deg=(0, 0, 25.0)):
    rng = np.random.default_rng(0)
    world = ms.make_scene(rng, 3000)
    drive = ms.SyntheticDrive(v_base=np.asarray(v), w_base=np.radians(w_deg),
                              T_base_lidar=ms.make_T_base_lidar(), t0_ns=T0)
    out = []
    for k in range(n_clouds):
        stamp = T0 + 1_000_000_000 + k * period_ns
        T_wl = drive.T_world_lidar(np.array([stamp]))[0]
        pts = se3.apply_T(se3.invert_T(T_wl), world)
        arr = np.zeros(len(pts), DTYPE)
        arr["x"], arr["y"], arr["z"] = pts.T
        arr["intensity"] = k
        arr["time"] = -rng.uniform(0, 0.1, len(pts))
        stamps = stamp + np.round(arr["time"].astype(float) * 1e9).astype(np.int64)
        out.append((stamp, arr, T_wl, stamps))
    return world, drive, out


def test_fused_points_land_on_the_world_points():
    world, drive, clouds = _clouds()
    tf = fusion.TemporalFusion(fusion.TemporalFusionConfig(window_size=6))
    for stamp, arr, T_wl, st in clouds:
        assert tf.add(stamp, "lidar", arr, T_wl, "time", "relative", st) == []
    fused = tf.fuse()
    assert fused.n_frames == 6 and fused.stamp_ns == clouds[-1][0]
    assert len(fused.points) == 6 * len(world)
    assert fused.points.dtype.names == DTYPE.names + ("age",)
    assert fused.points["age"].dtype == np.uint8
    xyz = np.column_stack([fused.points[c] for c in "xyz"]).astype(float)
    in_world = se3.apply_T(clouds[-1][2], xyz)
    for age in range(6):
        sel = fused.points["age"] == age
        np.testing.assert_allclose(in_world[sel], world, atol=5e-4)
        # age k carries the clouds k steps back (intensity tagged with the cloud index)
        assert np.all(fused.points["intensity"][sel] == 7 - age)
    # the per-point times are rewritten relative to the fused stamp, absolute times kept
    sel = fused.points["age"] == 3
    rel = fused.points["time"][sel].astype(float)
    np.testing.assert_allclose(fused.stamp_ns + rel * 1e9, clouds[4][3], atol=200)


def test_uint_time_field_becomes_signed_in_the_fused_cloud():
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("time_stamp", "<u4")])
    tf = fusion.TemporalFusion()
    for k in range(3):
        arr = np.zeros(5, dt)
        arr["time_stamp"] = np.arange(5) * 1000
        stamp = T0 + k * 100_000_000
        tf.add(stamp, "l", arr, np.eye(4), "time_stamp", "relative",
               stamp + arr["time_stamp"].astype(np.int64))
    fused = tf.fuse().points
    assert fused.dtype.fields["time_stamp"][0] == np.dtype("<i4")
    assert fused.dtype.fields["time_stamp"][1] == 12       # same offset
    oldest = fused["age"] == 2
    np.testing.assert_array_equal(fused["time_stamp"][oldest], np.arange(5) * 1000 - 200_000_000)


def test_window_is_bounded_and_resets_on_gap_and_time_jump():
    _, _, clouds = _clouds(12)
    tf = fusion.TemporalFusion(fusion.TemporalFusionConfig(window_size=4, max_gap_s=0.25))
    for stamp, arr, T, _st in clouds[:7]:
        tf.add(stamp, "lidar", arr, T)
        assert len(tf) <= 4
    assert tf.fuse().n_frames == 4
    # skip two clouds: a 0.3 s gap
    events = tf.add(clouds[9][0], "lidar", clouds[9][1], clouds[9][2])
    assert any(e.startswith("gap") for e in events) and len(tf) == 1
    events = tf.add(clouds[8][0], "lidar", clouds[8][1], clouds[8][2])
    assert any(e.startswith("time_jump") for e in events) and len(tf) == 1
    assert tf.resets == {"gap": 1, "time_jump": 1}


def test_max_age_trims_old_clouds():
    _, _, clouds = _clouds(6)
    cfg = fusion.TemporalFusionConfig(window_size=6, max_age_s=0.25, max_gap_s=1.0)
    tf = fusion.TemporalFusion(cfg)
    events = []
    for stamp, arr, T, _ in clouds:
        events += tf.add(stamp, "lidar", arr, T)
    assert len(tf) == 3                     # 0.0, 0.1, 0.2 s old
    assert any("older than" in e for e in events)


def test_layout_change_resets():
    _, _, clouds = _clouds(2)
    tf = fusion.TemporalFusion()
    tf.add(clouds[0][0], "lidar", clouds[0][1], clouds[0][2])
    other = np.zeros(10, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    events = tf.add(clouds[1][0], "lidar", other, clouds[1][2])
    assert events and events[0].startswith("layout_changed")
    assert tf.fuse().n_frames == 1


def test_pose_buffer_interpolates_and_extrapolates_briefly():
    _, drive, _ = _clouds(1)
    buf = fusion.PoseBuffer(buffer_s=5.0, max_extrapolation_s=0.05)
    st = T0 + np.arange(0, 1_000_000_001, 20_000_000)
    for s in st:
        buf.add(int(s), drive.T_world_base(np.array([s]))[0])
    q = int(T0 + 333_333_333)
    np.testing.assert_allclose(buf.pose_at(q), drive.T_world_base(np.array([q]))[0], atol=5e-3)
    q = int(st[-1] + 30_000_000)        # constant twist: extrapolation is exact
    np.testing.assert_allclose(buf.pose_at(q), drive.T_world_base(np.array([q]))[0], atol=1e-6)
    assert buf.pose_at(int(st[-1] + 80_000_000)) is None
    assert buf.pose_at(int(T0 - 1)) is None


def test_bad_config():
    with pytest.raises(ValueError):
        fusion.TemporalFusionConfig(window_size=0)
    with pytest.raises(ValueError):
        fusion.TemporalFusionConfig(window_size=300, age_dtype="uint8")


def test_config_yaml_is_the_dataclass_defaults():
    import pathlib

    from lidar_registration import params
    path = pathlib.Path(__file__).resolve().parents[2] / "config" / "temporal_fusion.yaml"
    flat = params.load_params_file(path, "temporal_fusion")
    assert params.config_from_dict(fusion.TemporalFusionConfig, flat) == \
        fusion.TemporalFusionConfig()


def test_pose_buffer_odom_scale():
    buf = fusion.PoseBuffer(odom_scale=1.1)
    T = np.eye(4)
    buf.add(0, T)
    T2 = np.eye(4)
    T2[0, 3] = 10.0
    buf.add(1_000_000_000, T2)
    assert buf.pose_at(500_000_000)[0, 3] == pytest.approx(5.5)


def test_point_budget_fuses_fewer_dense_frames():
    """A dense sensor fuses only as many of the newest frames as the point budget allows
    (the newest always); the age field says how many were fused."""
    _, _, clouds = _clouds(8)
    n = len(clouds[0][1])
    budgets = {0: 6, 3 * n: 3, n - 1: 1}  # budget -> frames fused (window 6)
    for budget, frames in budgets.items():
        tf = fusion.TemporalFusion(fusion.TemporalFusionConfig(window_size=6,
                                                               max_points=budget))
        for stamp, arr, T, _st in clouds[:7]:
            tf.add(stamp, "lidar", arr, T)
        fused = tf.fuse()
        ages = np.unique(fused.points["age"])
        assert fused.n_frames == frames == len(ages), budget
        assert ages.tolist() == list(range(frames))  # the newest ones
        assert len(fused.points) == frames * n
    with pytest.raises(ValueError):
        fusion.TemporalFusionConfig(max_points=-1)


def _reference_fuse(tf):
    """The fusion written plainly: every cloud's fields copied and re-transformed per call."""
    from lidar_registration import motion
    cfg, window = tf.config, list(tf._window)
    newest = window[-1]
    base = newest.array.dtype
    names = list(base.names)
    tfield = newest.time_field if newest.time_convention == "relative" else None
    formats = [base.fields[n][0] for n in names]
    if tfield in names and formats[names.index(tfield)].kind == "u" and len(window) > 1:
        formats[names.index(tfield)] = motion._signed_like(formats[names.index(tfield)])
    out_dtype = np.dtype({"names": names + [cfg.age_field],
                          "formats": formats + [np.dtype(cfg.age_dtype)],
                          "offsets": [base.fields[n][1] for n in names] + [base.itemsize],
                          "itemsize": base.itemsize + np.dtype(cfg.age_dtype).itemsize})
    entries = list(reversed(window))
    if cfg.max_points:
        total, keep = 0, 0
        for e in entries:
            total += len(e.array)
            if keep and total > cfg.max_points:
                break
            keep += 1
        entries = entries[:keep]
    chunks = []
    for age, e in enumerate(entries):
        chunk = np.zeros(len(e.array), out_dtype)
        for name in names:
            chunk[name] = e.array[name]
        if age:
            T = np.linalg.inv(newest.T_odom_sensor) @ e.T_odom_sensor
            xyz = np.column_stack([e.array[c] for c in "xyz"]).astype(float)
            moved = xyz @ T[:3, :3].T + T[:3, 3]
            for i, c in enumerate("xyz"):
                chunk[c] = moved[:, i]
            if tfield and e.time_field == tfield:
                rel = e.point_stamps_ns - newest.stamp_ns
                ft = out_dtype.fields[tfield][0]
                chunk[tfield] = rel * 1e-9 if ft.kind == "f" else np.clip(
                    rel, np.iinfo(ft).min, np.iinfo(ft).max)
        chunk[cfg.age_field] = age
        chunks.append(chunk)
    out = np.zeros(sum(len(c) for c in chunks), out_dtype)   # (concatenate drops padding)
    out[:] = np.concatenate(chunks)
    return out


@pytest.mark.parametrize("layout", ["velodyne", "uint_time_padded"])
@pytest.mark.parametrize("max_points", [0, 7000])
def test_fuse_equals_the_plain_reference(layout, max_points):
    """Cached templates, byte copies and row-wise transforms give the plain fusion's cloud:
    all fields identical, x y z to float32 round-off, is_dense right."""
    _, _, clouds = _clouds(n_clouds=10)
    padded = np.dtype({"names": ["x", "y", "z", "intensity", "t"],
                       "formats": ["<f4", "<f4", "<f4", "u1", "<u4"],
                       "offsets": [0, 4, 8, 13, 16], "itemsize": 24})
    tf = fusion.TemporalFusion(fusion.TemporalFusionConfig(window_size=6,
                                                           max_points=max_points))
    for k, (stamp, arr, T_wl, st) in enumerate(clouds):
        if layout == "uint_time_padded":
            a = np.zeros(len(arr), padded)
            for c in "xyz":
                a[c] = arr[c]
            a["intensity"] = k
            a["t"] = np.arange(len(a)) * 30
            st = stamp + a["t"].astype(np.int64)
            arr, field = a, "t"
        else:
            field = "time"
        if k == 7:                              # a NaN point in an older cloud
            arr = arr.copy()
            arr["y"][10] = np.nan
        tf.add(stamp, "lidar", arr, T_wl, field, "relative", st)
        fused = tf.fuse()
        ref = _reference_fuse(tf)
        assert fused.points.dtype == ref.dtype and len(fused.points) == len(ref)
        for name in ref.dtype.names:
            if name in "xyz":
                mag = np.abs(ref[name]).astype(float) + 1.0
                d = np.abs(fused.points[name].astype(float) - ref[name])
                assert np.all((d <= 2 * mag * 2.0**-24) | (np.isnan(d) & np.isnan(ref[name])))
            else:
                assert np.array_equal(fused.points[name], ref[name]), name
        dense = bool(np.isfinite(np.column_stack([ref[c] for c in "xyz"])).all())
        assert fused.is_dense is dense
        # the budget (2 clouds of 3000) drops the NaN cloud after two more
        assert dense is (k < 7 or bool(max_points and k >= 9))
    # the padding bytes of the fused cloud are zero (deterministic messages)
    if layout == "uint_time_padded":
        raw = fused.points.view(np.uint8).reshape(len(fused.points), -1)
        assert not raw[:, 12].any() and not raw[:, 14:16].any()


def test_pose_buffer_equals_the_whole_buffer_interpolation():
    rng = np.random.default_rng(5)
    buf = fusion.PoseBuffer(buffer_s=5.0)
    stamps = T0 + np.cumsum(rng.integers(15_000_000, 25_000_000, 60))
    from scipy.spatial.transform import Rotation
    poses = se3.make_T(Rotation.from_rotvec(rng.normal(size=(60, 3))), rng.normal(size=(60, 3)))
    for s, T in zip(stamps, poses, strict=True):
        buf.add(int(s), T)
    full = se3.PoseTrajectory.from_matrices(stamps, poses)
    for q in list(rng.integers(stamps[0], stamps[-1], 50)) + [stamps[0], stamps[7],
                                                              stamps[-1]]:
        assert np.array_equal(buf.pose_at(int(q)), full.pose_T(int(q)))


def test_is_dense_when_moving_overflows_float32():
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    a = np.zeros(10, dt)
    a["x"][3] = 3.0e38                          # finite, near the float32 limit
    tf = fusion.TemporalFusion()
    T_old = np.eye(4)
    T_new = np.eye(4)
    T_new[0, 3] = -1.0e38                       # the old cloud moves +1e38 in x: inf
    tf.add(T0, "lidar", a, T_old)
    assert tf.fuse().is_dense is True
    tf.add(T0 + 100_000_000, "lidar", np.zeros(10, dt), T_new)
    with np.errstate(over="ignore"):        # (the cast to float32 overflows, as it should)
        fused = tf.fuse()
    assert not np.isfinite(fused.points["x"]).all()
    assert fused.is_dense is False


@pytest.mark.parametrize("scale", [1.0, 0.93])
def test_pose_buffer_add_quat_gives_the_poses_of_add(scale):
    """Odometry kept as (quaternion, position) until a query needs the matrix: pose_at is
    bit for bit that of add(pose_to_matrix(pose)), interpolated, extrapolated, from a
    single sample and from pairs mixing both kinds of sample."""
    rng = np.random.default_rng(9)
    n = 40
    stamps = T0 + np.cumsum(rng.integers(15_000_000, 25_000_000, n))
    quats = rng.normal(size=(n, 4)) * rng.uniform(0.1, 10.0, (n, 1))   # not unit
    pos = rng.normal(size=(n, 3)) * 50
    a = fusion.PoseBuffer(buffer_s=0.5, odom_scale=scale)
    b = fusion.PoseBuffer(buffer_s=0.5, odom_scale=scale)
    mixed = fusion.PoseBuffer(buffer_s=0.5, odom_scale=scale)
    for k in range(n):
        s = int(stamps[k])
        T = pose_msg_matrix(quats[k], pos[k])
        assert a.add(s, T)
        assert b.add_quat(s, se3.normalized_quat(quats[k]), pos[k])
        assert (mixed.add(s, T) if k % 3 == 0 else
                mixed.add_quat(s, se3.normalized_quat(quats[k]), pos[k]))
        if k == 0:
            assert np.array_equal(b.pose_at(s), a.pose_at(s))          # a single sample
            assert b.pose_at(s + 1) is None
        lo = int(stamps[max(k - 8, 0)])
        for q in [*rng.integers(lo, s + 1, 3), s, s + 20_000_000]:     # + extrapolation
            ref = a.pose_at(int(q))
            for buf in (b, mixed):
                got = buf.pose_at(int(q))
                assert (got is None and ref is None) or np.array_equal(got, ref)
    assert not b.add_quat(int(stamps[-1]), se3.normalized_quat(quats[0]), pos[0])
    assert not b.add_quat(int(stamps[-1]) + 1, se3.normalized_quat(quats[0]), pos[0] * np.inf)
    assert len(b) == len(a)


def test_fused_dtype_follows_the_window():
    """The cached fused dtype: an unsigned relative time field is signed only while older
    clouds are fused, again unsigned after a reset, and a new layout gets its own dtype."""
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4")])
    dt2 = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4"), ("i", "<f4")])
    tf = fusion.TemporalFusion()
    kinds = []
    for k, (stamp, d) in enumerate([(0, dt), (1, dt), (2, dt), (9, dt), (10, dt2), (11, dt2)]):
        a = np.zeros(50, d)
        a["t"] = np.arange(50)
        st = T0 + stamp * 100_000_000 + a["t"].astype(np.int64)
        tf.add(T0 + stamp * 100_000_000, "lidar", a, np.eye(4), "t", "relative", st)
        fused = tf.fuse()
        kinds.append((fused.points.dtype["t"].kind, fused.points.dtype.names[-2:],
                      fused.n_frames))
        if k in (1, 2, 5):
            assert fused.points["t"][-1] < 0     # an older cloud's offset, signed
    assert kinds == [("u", ("t", "age"), 1),
                     ("i", ("t", "age"), 2), ("i", ("t", "age"), 3),
                     ("u", ("t", "age"), 1),       # gap: reset
                     ("u", ("i", "age"), 1),       # layout changed: reset
                     ("i", ("i", "age"), 2)]
