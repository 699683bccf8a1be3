"""Bag reading (MCAP, rosbag2 mcap / sqlite3, ROS 1) and MCAP writing."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from lidar_registration import msgs
from lidar_registration.io.bags import (
    BagReader,
    McapWriter,
    read_mcap_stream,
    write_rosbag2_metadata,
)
from lidar_registration.msgs import pointcloud2 as pc

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def imu(stamp_ns: int, k: float):
    return msgs.Imu(
        header=msgs.make_header(stamp_ns, "imu"),
        orientation=msgs.Quaternion(x=0.0, y=0.0, z=np.sin(k / 20), w=np.cos(k / 20)),
        orientation_covariance=np.arange(9, dtype=np.float64) * k,
        angular_velocity=msgs.Vector3(x=k, y=-k, z=0.5),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=msgs.Vector3(x=0.1, y=0.2, z=9.81 + k),
        linear_acceleration_covariance=np.zeros(9))


def string(text: str):
    return msgs.String(data=text)


def cloud(stamp_ns: int, n: int = 300):
    rng = np.random.default_rng(stamp_ns % 1000)
    return pc.create_cloud_xyz32(msgs.make_header(stamp_ns, "lidar"), rng.normal(size=(n, 3)))


def sample_messages():
    """(topic, msg, log_time_ns), deliberately NOT in log-time order."""
    out = []
    for i in range(20):
        out.append(("/imu/data", imu(T0 + i * 10 * MS, i), T0 + i * 10 * MS))
    for i in range(4):
        out.append(("/points", cloud(T0 + i * 50 * MS), T0 + i * 50 * MS + 5 * MS))
    for i in range(3):
        out.append(("/chatter", string(f"hello {i}"), T0 + i * 70 * MS + 1))
    return out  # written topic by topic: log times interleave across topics


def write_sample(path, chunk_size=1024 * 1024):
    items = sample_messages()
    with McapWriter(path, chunk_size=chunk_size) as w:
        for topic, m, t in items:
            w.write(topic, m, t)
    return items


def expected_order(items):
    return sorted(((t, topic, msgs.serialize(m)) for topic, m, t in items),
                  key=lambda x: x[0])


# -- MCAP -----------------------------------------------------------------------------------

def test_mcap_round_trip_is_byte_identical_in_log_time_order(tmp_path):
    path = tmp_path / "out.mcap"
    items = write_sample(path)
    got = [(m.log_time_ns, m.topic, bytes(m.data)) for m in BagReader(path).messages()]
    assert got == expected_order(items)
    # and the objects come back equal
    first_points = next(m for m in BagReader(path).messages() if m.topic == "/points")
    back = first_points.message()
    np.testing.assert_array_equal(pc.read_xyz(back)[0], pc.read_xyz(items[20][1])[0])


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_mcap_background_writer_writes_the_same_file(tmp_path, compression):
    """The writer's thread builds the same MCAP as the caller's thread, even when the
    caller is held back by a small in-flight budget."""
    items = sample_messages()
    paths = {}
    for background in (False, True):
        paths[background] = tmp_path / f"bg{background}.mcap"
        with McapWriter(paths[background], chunk_size=4096, compression=compression,
                        background=background, background_max_bytes=2000) as w:
            for topic, m, t in items:
                w.write(topic, m, t)
            w.flush()
            assert w.counts["/imu/data"] == 20
    assert paths[True].read_bytes() == paths[False].read_bytes()


def test_mcap_scratch_recording_reads_back_front_to_back(tmp_path):
    """A scratch recording (no CRCs, no indexes) holds every message, in write order."""
    items = sample_messages()
    path = tmp_path / "scratch.mcap"
    with McapWriter(path, chunk_size=4096, compression="none", scratch=True,
                    background=True) as w:
        for topic, m, t in items:
            w.write(topic, m, t)
    got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in read_mcap_stream(path)]
    assert got == [(topic, t, msgs.serialize(m)) for topic, m, t in items]


def test_mcap_background_writer_raises_its_error_on_close(tmp_path):
    w = McapWriter(tmp_path / "e.mcap", background=True)
    w.write_raw("/x", "std_msgs/msg/NoSuchType", b"\x00\x01\x00\x00", T0)
    with pytest.raises(RuntimeError, match="writing .*e.mcap failed"):
        w.close()
    w.close()  # closed once: a second close does nothing


def test_mcap_topics_counts_and_span(tmp_path):
    path = tmp_path / "out.mcap"
    write_sample(path)
    reader = BagReader(path)
    assert reader.kind == "mcap"
    topics = reader.topics()
    assert {k: (v.typename, v.count) for k, v in topics.items()} == {
        "/imu/data": ("sensor_msgs/msg/Imu", 20), "/points": ("sensor_msgs/msg/PointCloud2", 4),
        "/chatter": ("std_msgs/msg/String", 3)}
    assert topics["/imu/data"].first_ns == T0 and topics["/imu/data"].last_ns == T0 + 190 * MS
    assert topics["/imu/data"].rate_hz == pytest.approx(100.0)
    assert reader.time_span_ns() == (T0, T0 + 190 * MS)
    assert reader.topics_of_type("sensor_msgs/msg/PointCloud2") == ["/points"]


def test_mcap_topics_from_the_summary_alone_match_reading_every_message(tmp_path,
                                                                         monkeypatch):
    """``exact_spans=False`` (what ``process`` asks for): the topics, types, counts and
    order of reading every message, from the summary alone; spans to a chunk (they hold
    the exact ones); a channel without messages is no topic either way."""
    from mcap.writer import Writer

    path = tmp_path / "out.mcap"
    write_sample(path, chunk_size=2000)  # several chunks
    exact = BagReader(path).topics()
    import mcap.reader

    def no_reading(*args, **kwargs):
        raise AssertionError("read the messages")

    with monkeypatch.context() as m:  # the summary alone: no message is read
        m.setattr(mcap.reader.SeekingReader, "iter_messages", no_reading)
        m.setattr(mcap.reader.NonSeekingReader, "iter_messages", no_reading)
        fast = BagReader(path, exact_spans=False).topics()
        with pytest.raises(AssertionError, match="read the messages"):
            BagReader(path).topics()
    assert [(k, v.typename, v.count) for k, v in fast.items()] == \
        [(k, v.typename, v.count) for k, v in exact.items()]
    for k, v in fast.items():
        assert v.first_ns <= exact[k].first_ns and v.last_ns >= exact[k].last_ns, k
    empty = tmp_path / "empty_channel.mcap"
    with open(empty, "wb") as stream:
        w = Writer(stream)
        w.start()
        sid = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        w.register_channel("/declared", "cdr", sid)
        used = w.register_channel("/chatter", "cdr", sid)
        w.add_message(used, T0, msgs.serialize(string("hi")), T0)
        w.finish()
    for reader in (BagReader(empty), BagReader(empty, exact_spans=False)):
        assert {k: v.count for k, v in reader.topics().items()} == {"/chatter": 1}


def test_topic_filter_and_inclusive_time_window(tmp_path):
    path = tmp_path / "out.mcap"
    items = write_sample(path)
    reader = BagReader(path)
    only = list(reader.messages(topics=["/points", "/chatter"]))
    assert {m.topic for m in only} == {"/points", "/chatter"} and len(only) == 7
    start, end = T0 + 50 * MS, T0 + 100 * MS
    window = list(reader.messages(start_ns=start, end_ns=end))
    want = [x for x in expected_order(items) if start <= x[0] <= end]
    assert [(m.log_time_ns, m.topic) for m in window] == [(t, tp) for t, tp, _ in want]
    assert window[0].log_time_ns == start and window[-1].log_time_ns == end  # inclusive
    both = list(reader.messages(topics=["/imu/data"], start_ns=start, end_ns=end))
    assert [m.log_time_ns for m in both] == [T0 + k * 10 * MS for k in range(5, 11)]


def test_mcap_schemas_channels_and_chunks(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "out.mcap"
    write_sample(path, chunk_size=4096)
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.profile == "ros2"
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"sensor_msgs/msg/Imu", "sensor_msgs/msg/PointCloud2",
                            "std_msgs/msg/String"}
    for name, schema in schemas.items():
        assert schema.encoding == "ros2msg"
        text = schema.data.decode()
        assert text == msgs.msgdef(name)
    imu_def = schemas["sensor_msgs/msg/Imu"].data.decode()
    # the full concatenated definition: every nested type after an 80-'=' separator
    for nested in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion",
                   "geometry_msgs/Vector3"):
        assert f"{'=' * 80}\nMSG: {nested}\n" in imu_def
    assert all(c.message_encoding == "cdr" for c in summary.channels.values())
    assert len(summary.chunk_indexes) > 1
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}


def test_mcap_written_file_decodes_with_mcap_ros2(tmp_path):
    """An independent decoder (mcap_ros2, from the schema text alone) reads our files."""
    from mcap_ros2.reader import read_ros2_messages

    path = tmp_path / "out.mcap"
    write_sample(path)
    decoded = list(read_ros2_messages(str(path), topics=["/imu/data", "/chatter"]))
    assert len(decoded) == 23
    imus = [d.ros_msg for d in decoded if d.channel.topic == "/imu/data"]
    assert imus[7].header.frame_id == "imu"
    assert imus[7].angular_velocity.x == 7.0 and imus[7].linear_acceleration.z == 9.81 + 7
    assert imus[7].header.stamp.nanosec == (T0 + 70 * MS) % 1_000_000_000
    chats = [d.ros_msg.data for d in decoded if d.channel.topic == "/chatter"]
    assert chats == ["hello 0", "hello 1", "hello 2"]


def test_latched_topic_gets_transient_local_metadata(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "tf.mcap"
    tf = msgs.TFMessage(transforms=[])
    with McapWriter(path) as w:
        w.write("/tf_static", tf, T0)
        w.write("/tf", tf, T0)
    with open(path, "rb") as f:
        channels = {c.topic: c for c in make_reader(f).get_summary().channels.values()}
    qos = yaml.safe_load(channels["/tf_static"].metadata["offered_qos_profiles"])
    assert qos[0]["durability"] == "transient_local" and qos[0]["reliability"] == "reliable"
    assert "offered_qos_profiles" not in channels["/tf"].metadata


def test_read_mcap_stream_on_a_truncated_file(tmp_path):
    path = tmp_path / "out.mcap"
    items = write_sample(path, chunk_size=2048)
    full = list(read_mcap_stream(path))
    # the stream reader returns file order (write order), every message
    assert [(m.log_time_ns, m.topic, bytes(m.data)) for m in full] == \
        [(t, topic, msgs.serialize(m)) for topic, m, t in items]
    raw = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[:len(raw) // 2])
    partial = list(read_mcap_stream(cut))
    assert 0 < len(partial) < len(full)
    # what comes back is a correct prefix, complete chunks only
    assert [(m.topic, bytes(m.data)) for m in partial] == \
        [(m.topic, bytes(m.data)) for m in full[:len(partial)]]


# -- rosbag2 folders --------------------------------------------------------------------------

def test_write_rosbag2_metadata_opens_with_rosbags_anyreader(tmp_path):
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "bag"
    bag.mkdir()
    items = write_sample(bag / "bag_0.mcap")
    with McapWriter(bag / "bag_1.mcap") as w:  # a second file, later in time
        w.write("/tf_static", msgs.TFMessage(transforms=[]), T0 + 500 * MS)
    meta = write_rosbag2_metadata(bag)
    doc = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
    assert doc["message_count"] == len(items) + 1
    assert doc["version"] == 9 and doc["storage_identifier"] == "mcap"
    meta_topics = {t["topic_metadata"]["name"]: t for t in doc["topics_with_message_count"]}
    tf_static = meta_topics["/tf_static"]["topic_metadata"]
    # version 9: offered QoS profiles are a YAML sequence, not a string
    assert tf_static["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert meta_topics["/imu/data"]["topic_metadata"]["offered_qos_profiles"] == []
    assert meta_topics["/imu/data"]["topic_metadata"]["type_description_hash"] == \
        msgs.type_hash("sensor_msgs/msg/Imu")
    with AnyReader([bag], default_typestore=msgs.TYPESTORE) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {"/imu/data": 20, "/points": 4, "/chatter": 3, "/tf_static": 1}
        got = [(t, c.topic, bytes(raw)) for c, t, raw in reader.messages()]
        assert reader.duration == 500 * MS + 1
    want = expected_order(items) + [(T0 + 500 * MS, "/tf_static",
                                     msgs.serialize(msgs.TFMessage(transforms=[])))]
    assert got == want
    # and our own reader reads the folder across both files in log-time order
    ours = [(m.log_time_ns, m.topic, bytes(m.data)) for m in BagReader(bag).messages()]
    assert ours == want


def test_rosbag2_sqlite3_folder(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    bag = tmp_path / "sqlite_bag"
    items = sample_messages()
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conns = {}
        for topic, m, t in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, m.__msgtype__, typestore=msgs.TYPESTORE)
            w.write(conns[topic], t, msgs.serialize(m))
    assert list(bag.glob("*.db3"))
    reader = BagReader(bag)
    assert reader.kind == "rosbag2"
    topics = reader.topics()
    assert {k: v.count for k, v in topics.items()} == {"/imu/data": 20, "/points": 4,
                                                       "/chatter": 3}
    assert topics["/points"].first_ns == T0 + 5 * MS
    assert topics["/points"].last_ns == T0 + 155 * MS
    got = [(m.log_time_ns, m.topic, bytes(m.data)) for m in reader.messages()]
    assert got == expected_order(items)
    window = list(reader.messages(topics=["/imu/data"], start_ns=T0 + 30 * MS,
                                  end_ns=T0 + 60 * MS))
    assert [m.log_time_ns for m in window] == [T0 + k * 10 * MS for k in range(3, 7)]
    assert window[0].message().angular_velocity.x == 3.0


def test_ros1_bag_is_converted_to_ros2_cdr(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    Imu1 = ros1.types["sensor_msgs/msg/Imu"]
    Header1 = ros1.types["std_msgs/msg/Header"]
    Time1 = ros1.types["builtin_interfaces/msg/Time"]
    Quat1 = ros1.types["geometry_msgs/msg/Quaternion"]
    Vec1 = ros1.types["geometry_msgs/msg/Vector3"]
    String1 = ros1.types["std_msgs/msg/String"]
    path = tmp_path / "old.bag"
    with Writer(path) as w:
        c_imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ros1)
        c_str = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ros1)
        for i in range(5):
            t = T0 + i * 20 * MS
            m = Imu1(header=Header1(seq=i, stamp=Time1(sec=t // 10**9, nanosec=t % 10**9),
                                    frame_id="imu_link"),
                     orientation=Quat1(x=0.0, y=0.0, z=0.0, w=1.0),
                     orientation_covariance=np.zeros(9),
                     angular_velocity=Vec1(x=float(i), y=0.0, z=0.0),
                     angular_velocity_covariance=np.zeros(9),
                     linear_acceleration=Vec1(x=0.0, y=0.0, z=9.8),
                     linear_acceleration_covariance=np.full(9, 0.01))
            w.write(c_imu, t, ros1.serialize_ros1(m, "sensor_msgs/msg/Imu"))
            w.write(c_str, t + 5 * MS, ros1.serialize_ros1(String1(data=f"s{i}"),
                                                           "std_msgs/msg/String"))
    reader = BagReader(path)
    assert reader.kind == "ros1"
    assert {k: (v.typename, v.count) for k, v in reader.topics().items()} == {
        "/imu": ("sensor_msgs/msg/Imu", 5), "/chatter": ("std_msgs/msg/String", 5)}
    out = list(reader.messages())
    assert [m.log_time_ns for m in out] == sorted(m.log_time_ns for m in out)
    imus = [msgs.deserialize(m.data, m.typename) for m in out if m.topic == "/imu"]
    assert [x.angular_velocity.x for x in imus] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert imus[3].header.frame_id == "imu_link"
    assert msgs.stamp_to_ns(imus[3].header.stamp) == T0 + 60 * MS
    np.testing.assert_array_equal(imus[0].linear_acceleration_covariance, np.full(9, 0.01))
    # the converted bytes are exactly what our ROS 2 model serialises
    assert bytes(out[0].data) == msgs.serialize(imus[0])
    assert [m.message().data for m in out if m.topic == "/chatter"] == \
        [f"s{i}" for i in range(5)]
    assert len(list(reader.messages(topics=["/chatter"], start_ns=T0 + 20 * MS))) == 4


# -- the real recordings ------------------------------------------------------------------------

def test_real_rosbag2_counts_match_their_metadata(husky_bag, vlp16_bag):
    for bag in (husky_bag, vlp16_bag):
        doc = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        want = {t["topic_metadata"]["name"]: (t["topic_metadata"]["type"], t["message_count"])
                for t in doc["topics_with_message_count"]}
        reader = BagReader(bag)
        assert {k: (v.typename, v.count) for k, v in reader.topics().items()} == want
        for t in doc["topics_with_message_count"]:  # RIHS01 hashes as recorded
            meta = t["topic_metadata"]
            assert msgs.type_hash(meta["type"]) == meta["type_description_hash"]
        start = doc["starting_time"]["nanoseconds_since_epoch"]
        assert reader.time_span_ns() == (start, start + doc["duration"]["nanoseconds"])


def test_real_bag_log_time_order_and_window(husky_bag):
    reader = BagReader(husky_bag)
    start, _ = reader.time_span_ns()
    window = list(reader.messages(start_ns=start + 10 * 10**9, end_ns=start + 20 * 10**9))
    times = [m.log_time_ns for m in window]
    assert times == sorted(times)
    assert times[0] >= start + 10 * 10**9 and times[-1] <= start + 20 * 10**9
    by_topic = {}
    for m in window:
        by_topic[m.topic] = by_topic.get(m.topic, 0) + 1
    # 10 s of IMU at 30 Hz, odometry at 10 Hz, GNSS at 2.5 Hz
    assert by_topic["/imu/data"] == pytest.approx(300, rel=0.1)
    assert by_topic["/odom"] == pytest.approx(100, rel=0.1)
    assert by_topic["/gnss/fix"] == pytest.approx(25, rel=0.2)
    fix = next(m for m in window if m.topic == "/gnss/fix").message()
    assert 42.3 < fix.latitude < 42.45 and -71.2 < fix.longitude < -71.1
