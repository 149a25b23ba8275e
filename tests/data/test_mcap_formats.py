"""MCAP breadth: Foxglove protobuf (CompressedImage, H.264 CompressedVideo, PoseInFrame, FrameTransform(s))
and ROS 1 recordings, written by the official writers (mcap-protobuf-support with the compiled Foxglove
schemas, mcap-ros1-support), read back through the official decoders; their bad input."""

from __future__ import annotations

import math
from pathlib import Path

import av
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from mcap_ros1.writer import Writer as Ros1Writer

from dawn_data.convert import convert
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.geometry import yaw_to_quaternion_xyzw
from dawn_data.records import Camera
from dawn_data.sources.mcap import (
    CalibrationMessage,
    ChannelDecoder,
    ImageMessage,
    McapSource,
    TransformMessage,
)
from dawn_data.sources.mcap.video import h264_frame_info, nal_unit_types
from dawn_data.synth import mcap_format as fmt
from dawn_data.synth import render
from dawn_data.synth.world import simulate_log
from dawn_data.validate import validate
from tests.fixtures.data_cli import assert_bad_input, run
from tests.fixtures.mcap_messages import (
    OUT,
    PROPS,
    T0_NS,
    channel_types,
    frame_ids,
    quats,
    reals,
    ros_codec,
    stamps,
    vec3,
)
from tests.fixtures.mcap_messages import jpeg as _jpeg
from tests.fixtures.mcap_messages import ms as _ms
from tests.fixtures.mcap_messages import unit as _unit
from tests.fixtures.pattern_source import pattern_image

# the MD5 sums of these ROS 1 types as the ROS packages publish them (rosmsg md5)
ROS1_MD5 = {
    "sensor_msgs/CompressedImage": "8f7a12909da2c9d3332d540a0977563f",
    "sensor_msgs/CameraInfo": "c9a58c1b0b154e0e6da7578cb991d214",
    "nav_msgs/Odometry": "cd5e73d190d741a2f92e81eda573aca7",
    "geometry_msgs/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "tf2_msgs/TFMessage": "94810edda583a504dfda3829e70d7eec",
}
W, H = 64, 48


def _protobuf_recording(path: Path, messages, compression=CompressionType.ZSTD, enable_crcs: bool = True):
    """[(log_time_ns, topic, foxglove type, message dict)] written by mcap-protobuf-support's writer."""
    with open(path, "wb") as f:
        writer = ProtobufWriter(f, compression=compression, enable_crcs=enable_crcs)
        for t, topic, name, fields in sorted(messages, key=lambda m: m[0]):
            writer.write_message(topic, fmt.protobuf_message(name, fields), t, t)
        writer.finish()
    return path


def _ros1_recording(path: Path, messages):
    """[(log_time_ns, topic, ROS 1 type, ROS 2 style message dict)] written by mcap-ros1-support's writer."""
    seq: dict[str, int] = {}
    with open(path, "wb") as f:
        writer = Ros1Writer(f)
        for t, topic, name, fields in sorted(messages, key=lambda m: m[0]):
            seq[topic] = seq.get(topic, -1) + 1
            message = fmt.ros1_message(name, fmt.ros1_fields(fields, seq[topic]))
            writer.write_message(topic, message, t, t, seq[topic])
        writer.finish()
    return path


def _h264(n: int, first: int = 0) -> list[bytes]:
    """n access units of pattern_image(first..), as the synthetic writer encodes its camera."""
    stream = fmt.H264Stream(W, H, 10.0)
    out = [stream.encode(pattern_image(first + k, H, W)) for k in range(n)]
    stream.close()
    return out


def _reference_decode(units: list[bytes]) -> list[np.ndarray]:
    """Every picture of an H.264 stream, decoded start to end by PyAV with its default settings."""
    ctx = av.CodecContext.create("h264", "r")
    frames = []
    for unit in units:
        frames += ctx.decode(av.Packet(unit))
    frames += ctx.decode(None)
    return [f.to_ndarray(format="rgb24") for f in frames]


def _pose_stream(t_ns: list[int], speed: float = 5.0) -> list[tuple[int, str, str, dict]]:
    q = yaw_to_quaternion_xyzw(0.1)
    return [
        (
            t,
            "/pose",
            "foxglove.PoseInFrame",
            fmt.json_pose_in_frame(t, "map", (speed * (t - T0_NS) * 1e-9, 1, 0), q),
        )
        for t in t_ns
    ]


def _video_stream(
    t_ns: list[int], units: list[bytes], fmt_: str = "h264"
) -> list[tuple[int, str, str, dict]]:
    return [
        (t, "/video", "foxglove.CompressedVideo", fmt.foxglove_compressed_video(t, "cam", u, fmt_))
        for t, u in zip(t_ns, units)
    ]


# ---------------------------------------------------------------------------------------------
# The synthetic writer's protobuf and ros1 flavours, read back by the official decoders


def test_protobuf_and_ros1_flavours_are_what_the_official_writers_record(tmp_path):
    seconds = 3.0
    src = tmp_path / "src"
    fmt.write(src, logs=4, seconds=seconds, image_size=(160, 96))
    pb_path, ros1_path = src / "synth-0000-0002.mcap", src / "synth-0000-0003.mcap"
    with open(pb_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory()])
        assert reader.get_header().profile == ""
        assert "mcap-protobuf-support" in reader.get_header().library
        summary = reader.get_summary()
        got = channel_types(summary)
        assert got == {
            fmt.TOPICS["protobuf"][k]: (v, "protobuf", "protobuf") for k, v in fmt._PROTOBUF_TYPES.items()
        }
        decoded = {}
        for _, channel, message, obj in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append((message, obj))
    world = simulate_log(0, 2, seconds, hz=fmt.SIM_HZ)
    video = decoded["/camera/front/video"]
    assert len(video) == 30 and {obj.format for _, obj in video} == {"h264"}
    units = [obj.data for _, obj in video]
    for k, unit in enumerate(units):
        types = {t for t, _ in nal_unit_types(unit)}
        if k % fmt.VIDEO_KEYFRAME_EVERY == 0:
            assert {5, 7, 8} <= types  # IDR with its SPS and PPS
        else:
            assert 5 not in types and 1 in types
        assert not h264_frame_info(unit).b_frame
    cam = render.front_camera(160, 96, hfov_deg=fmt.HFOV_DEG)
    pictures = _reference_decode(units)
    assert len(pictures) == 30
    for k in (0, 5, 17, 29):
        stamp = video[k][1].timestamp.ToNanoseconds()
        i = int(np.flatnonzero(world.t_us * 1000 == stamp)[0])
        err = np.abs(pictures[k].astype(int) - render.render(world, i, cam)).mean()
        assert err < 4, (k, err)
    tf = decoded["/tf"]
    assert len(tf) == (int(seconds * fmt.SIM_HZ) - fmt.POSE_START) // fmt.POSE_EVERY
    for message, obj in tf[:10]:
        (t,) = obj.transforms
        i = int(np.flatnonzero(world.t_us * 1000 == t.timestamp.ToNanoseconds())[0])
        assert (t.parent_frame_id, t.child_frame_id) == ("odom", "base_link")
        assert (t.translation.x, t.translation.y) == pytest.approx(tuple(world.ego[i, :2]), abs=1e-9)
        assert 2 * math.atan2(t.rotation.z, t.rotation.w) == pytest.approx(world.ego[i, 3], abs=1e-9)
        assert message.log_time > t.timestamp.ToNanoseconds()
    (static,) = decoded["/tf_static"][0][1].transforms
    assert (static.parent_frame_id, static.child_frame_id) == ("base_link", "camera_front")
    cal = decoded["/camera/front/calibration"][0][1]
    assert (cal.width, cal.height, len(cal.K), len(cal.P)) == (160, 96, 9, 12)

    with open(ros1_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros1DecoderFactory()])
        assert reader.get_header().profile == "ros1"
        assert "mcap-ros1-support" in reader.get_header().library
        summary = reader.get_summary()
        for c in summary.channels.values():
            schema = summary.schemas[c.schema_id]
            assert (c.message_encoding, schema.encoding) == ("ros1", "ros1msg")
            assert schema.data.decode() == fmt.ROS1_DEFINITIONS[schema.name]
        decoded = {}
        for _, channel, message, obj in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append((message, obj))
    assert {name: fmt._ros1_classes(name)[name]._md5sum for name in fmt.ROS1_DEFINITIONS} == ROS1_MD5
    world = simulate_log(0, 3, seconds, hz=fmt.SIM_HZ)
    odom = decoded["/odom"]
    assert [obj.header.seq for _, obj in odom] == list(range(len(odom)))
    for _, obj in odom[:10]:
        i = int(np.flatnonzero(world.t_us * 1000 == obj.header.stamp.to_nsec())[0])
        assert (obj.header.frame_id, obj.child_frame_id) == ("map", "base_link")
        assert obj.pose.pose.position.x == pytest.approx(world.ego[i, 0], abs=1e-9)
        assert obj.twist.twist.linear.x == pytest.approx(world.ego[i, 4], abs=1e-9)
        assert obj.twist.twist.angular.z == pytest.approx(world.ego[i, 8], abs=1e-9)
    image = decoded["/camera/front/image_raw/compressed"][0][1]
    assert image.format == "rgb8; jpeg compressed bgr8" and image.data[:2] == b"\xff\xd8"
    info = decoded["/camera/front/camera_info"][0][1]
    assert (info.width, info.height, len(info.K), info.distortion_model) == (160, 96, 9, "plumb_bob")
    tf = decoded["/tf_static"][0][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("base_link", "camera_front")


# ---------------------------------------------------------------------------------------------
# Round trips of every message through the official writers' encoders and the reader


def _protobuf_decoder(name: str) -> ChannelDecoder:
    cls = type(fmt.protobuf_message(name, {}))
    data = build_file_descriptor_set(cls).SerializeToString()
    schema = Schema(id=1, name=name, encoding="protobuf", data=data)
    channel = Channel(id=1, topic="/t", message_encoding="protobuf", schema_id=1, metadata={})
    return ChannelDecoder(Path("rec.mcap"), channel, schema)


def _protobuf(name: str, fields: dict) -> tuple[ChannelDecoder, bytes]:
    return _protobuf_decoder(name), fmt.protobuf_message(name, fields).SerializeToString()


@PROPS
@given(stamp=stamps, frame=frame_ids, data=st.binary(max_size=64), p=vec3, q=quats)
def test_protobuf_messages_round_trip(stamp, frame, data, p, q):
    for name in ("foxglove.CompressedImage", "foxglove.CompressedVideo"):
        decoder, payload = _protobuf(name, fmt.foxglove_compressed_video(stamp, frame, data, "fmt"))
        assert decoder(payload) == ImageMessage(stamp, frame, "fmt", data)
    decoder, payload = _protobuf("foxglove.PoseInFrame", fmt.json_pose_in_frame(stamp, frame, p, q))
    got = decoder(payload)
    assert (got.stamp_ns, got.frame_id, got.child_frame_id, got.position) == (stamp, frame, None, p)
    assert got.orientation == pytest.approx(_unit(q))
    decoder, payload = _protobuf("foxglove.FrameTransform", fmt.json_frame_transform(stamp, frame, "b", p, q))
    got = decoder(payload)
    assert isinstance(got, TransformMessage) and (got.stamp_ns, got.parent, got.child, got.translation) == (
        stamp,
        frame,
        "b",
        p,
    )
    tfs = fmt.json_frame_transforms([(stamp, frame, "b", p, q), (stamp, "b", "c", (0.0, 0.0, 0.0), q)])
    decoder, payload = _protobuf("foxglove.FrameTransforms", tfs)
    assert [(t.parent, t.child, t.translation) for t in decoder(payload)] == [
        (frame, "b", p),
        ("b", "c", (0, 0, 0)),
    ]


@PROPS
@given(
    stamp=stamps, w=st.integers(1, 8000), h=st.integers(1, 8000), k=st.lists(reals, min_size=9, max_size=9)
)
def test_protobuf_and_ros1_calibration_round_trip(stamp, w, h, k):
    cam = Camera("c", w, h, np.array(k).reshape(3, 3), np.eye(4))
    expect = CalibrationMessage(stamp, "cam", w, h, tuple(k))
    decoder, payload = _protobuf("foxglove.CameraCalibration", fmt.json_camera_calibration(stamp, "cam", cam))
    assert decoder(payload) == expect
    decoder, payload = ros_codec("ros1", "sensor_msgs/msg/CameraInfo", fmt.ros_camera_info(stamp, "cam", cam))
    assert decoder(payload) == expect


_PROTOBUF_VALID = {
    "foxglove.CompressedVideo": fmt.foxglove_compressed_video(T0_NS, "cam", b"\x00\x00\x01\x65"),
    "foxglove.PoseInFrame": fmt.json_pose_in_frame(T0_NS, "map", (1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8)),
    "foxglove.FrameTransform": fmt.json_frame_transform(
        T0_NS, "a", "b", (1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8)
    ),
    "foxglove.FrameTransforms": fmt.json_frame_transforms(
        [(T0_NS, "a", "b", (1.0, 2.0, 3.0), (0, 0, 0.6, 0.8))]
    ),
    "foxglove.CameraCalibration": fmt.json_camera_calibration(
        T0_NS, "c", Camera("c", 4, 2, np.eye(3), np.eye(4))
    ),
}


def _submessages(message, path=()):
    """Paths of every singular sub-message field: those protobuf knows to be present or absent."""
    from google.protobuf.message import Message

    for field, value in message.ListFields():
        if field.message_type is None:
            continue
        if isinstance(value, Message):
            yield path + (field.name,)
            yield from _submessages(value, path + (field.name,))
        else:  # repeated: each element's own sub-messages
            for k, item in enumerate(value):
                yield from _submessages(item, path + (field.name, k))


def _clear(message, path):
    node = message
    for step in path[:-1]:
        node = getattr(node, step) if isinstance(step, str) else node[step]
    node.ClearField(path[-1])


@pytest.mark.parametrize("name", sorted(_PROTOBUF_VALID))
def test_protobuf_messages_missing_a_sub_message_are_refused(name):
    decoder = _protobuf_decoder(name)
    valid = fmt.protobuf_message(name, _PROTOBUF_VALID[name])
    decoder(valid.SerializeToString())
    paths = list(_submessages(valid))
    assert paths
    for path in paths:
        bad = type(valid)()
        bad.CopyFrom(valid)
        _clear(bad, path)
        with pytest.raises(DawnDataError, match=f"missing field '{path[-1]}'") as e:
            decoder(bad.SerializeToString(), 42)
        assert e.value.path == "rec.mcap" and "topic /t" in e.value.problem and "42" in e.value.problem
    zero = fmt.json_pose_in_frame(T0_NS, "map", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(DawnDataError, match="zero length"):
        _protobuf_decoder("foxglove.PoseInFrame")(
            fmt.protobuf_message("foxglove.PoseInFrame", zero).SerializeToString()
        )


_ROS1_SAMPLES = {  # ROS 2 names and fields, written in their ROS 1 spelling
    "sensor_msgs/msg/CompressedImage": fmt.ros_compressed_image(T0_NS, "c", b"abc", "jpeg"),
    "sensor_msgs/msg/CameraInfo": fmt.ros_camera_info(T0_NS, "c", Camera("c", 4, 2, np.eye(3), np.eye(4))),
    "nav_msgs/msg/Odometry": fmt.ros_odometry(T0_NS, "m", "b", (1, 2, 3), (0, 0, 0, 1), (1, 0, 0), (0, 0, 1)),
    "geometry_msgs/msg/PoseStamped": fmt.ros_pose_stamped(T0_NS, "m", (1, 2, 3), (0, 0, 0, 1)),
    "tf2_msgs/msg/TFMessage": fmt.ros_tf_message([(T0_NS, "a", "b", (1, 2, 3), (0, 0, 0, 1))]),
}


@PROPS
@given(
    name=st.sampled_from(sorted(_ROS1_SAMPLES) + sorted(_PROTOBUF_VALID)),
    payload=st.binary(max_size=120),
    cut=st.floats(0, 0.99),
)
def test_binary_garbage_and_truncation_are_refused_with_dawn_data_error_only(name, payload, cut):
    if name in _ROS1_SAMPLES:
        decoder, valid = ros_codec("ros1", name, _ROS1_SAMPLES[name])
    else:
        decoder, valid = _protobuf(name, _PROTOBUF_VALID[name])
    for data in (payload, valid[: int(len(valid) * cut)]):
        try:
            decoder(data)  # protobuf may read garbage as a message; it must then be a whole one
        except DawnDataError:
            pass
    # a cut that shortens the last field can still decode: ROS 1 byte strings and lists of
    # protobuf repeated fields; everywhere else any cut is refused
    if name in (
        "nav_msgs/msg/Odometry",
        "geometry_msgs/msg/PoseStamped",
        "foxglove.PoseInFrame",
        "foxglove.FrameTransform",
    ):
        with pytest.raises(DawnDataError):
            decoder(valid[: int(len(valid) * cut)])


def test_unknown_or_broken_definitions_are_refused():
    channel = Channel(id=1, topic="/t", message_encoding="protobuf", schema_id=1, metadata={})
    cls = type(fmt.protobuf_message("foxglove.PoseInFrame", {}))
    fds = build_file_descriptor_set(cls).SerializeToString()
    with pytest.raises(DawnDataError, match="does not parse"):
        ChannelDecoder(
            Path("r.mcap"),
            channel,
            Schema(id=1, name="foxglove.PoseInFrame", encoding="protobuf", data=b"\x0a\xff"),
        )
    with pytest.raises(DawnDataError, match="does not parse"):  # the set lacks the named type
        ChannelDecoder(
            Path("r.mcap"),
            channel,
            Schema(id=1, name="foxglove.FrameTransform", encoding="protobuf", data=fds),
        )
    with pytest.raises(DawnDataError, match="not a message type this reader knows"):
        ChannelDecoder(
            Path("r.mcap"), channel, Schema(id=1, name="acme.Lidar", encoding="protobuf", data=fds)
        )
    ros1 = Channel(id=1, topic="/t", message_encoding="ros1", schema_id=1, metadata={})
    with pytest.raises(DawnDataError, match="does not parse"):
        ChannelDecoder(
            Path("r.mcap"),
            ros1,
            Schema(id=1, name="nav_msgs/Odometry", encoding="ros1msg", data=b"Header @@"),
        )


# ---------------------------------------------------------------------------------------------
# Recordings of the other Foxglove and ROS 1 messages: default topics, poses, calibration


def _protobuf_side_topics(t_ns: list[int]) -> list[tuple[int, str, str, dict]]:
    cam = Camera("c", W, H, np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), np.eye(4))
    static = fmt.json_frame_transforms([(T0_NS, "base_link", "cam", (1.5, 0.0, 1.2), (-0.5, 0.5, -0.5, 0.5))])
    return [(T0_NS, "/tf_static", "foxglove.FrameTransforms", static)] + [
        (t, "/calibration", "foxglove.CameraCalibration", fmt.json_camera_calibration(t, "cam", cam))
        for t in t_ns
    ]


def test_protobuf_images_poses_and_transforms_convert_with_default_topics(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    t_img = _ms(*range(0, 2001, 100))
    t_pose = _ms(*range(0, 2001, 20))
    images = [
        (t, "/cam", "foxglove.CompressedImage", fmt.json_compressed_image(t, "cam", _jpeg(40 + 5 * k, W, H)))
        for k, t in enumerate(t_img)
    ]

    def tf(t):  # a /tf message as a localiser publishes it: map -> odom and odom -> base_link at once
        x = 5.0 * (t - T0_NS) * 1e-9
        q = yaw_to_quaternion_xyzw(0.1)
        return fmt.json_frame_transforms(
            [(t, "map", "odom", (100.0, 0, 0), (0, 0, 0, 1)), (t, "odom", "base_link", (x, 2, 0), q)]
        )

    transforms = [(t, "/tf", "foxglove.FrameTransforms", tf(t)) for t in t_pose]
    _protobuf_recording(
        src / "pose.mcap", _protobuf_side_topics(t_img) + images + transforms + _pose_stream(t_pose)
    )
    rec = McapSource(src).read_log("pose")
    assert "camera /cam, ego pose /pose" in rec.description  # PoseInFrame before transforms
    # the first image is on the first pose: that pose as it is, with no velocity yet
    assert [f.timestamp_us for f in rec.frames] == [t // 1000 for t in t_img]
    assert rec.frames[0].ego_vx is None
    np.testing.assert_allclose([f.ego_x for f in rec.frames], [0.5 * k for k in range(21)], atol=1e-9)
    # global (5, 0) m/s seen from a heading of 0.1 rad
    np.testing.assert_allclose([f.ego_vx for f in rec.frames[1:]], 5.0 * math.cos(0.1), atol=1e-9)
    np.testing.assert_allclose([f.ego_vy for f in rec.frames[1:]], -5.0 * math.sin(0.1), atol=1e-9)
    assert rec.frames[3].ego_yaw == pytest.approx(0.1)
    np.testing.assert_allclose(rec.camera.intrinsics, [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    np.testing.assert_allclose(rec.camera.sensor2ego[:3, 3], [1.5, 0.0, 1.2])
    np.testing.assert_allclose(rec.camera.sensor2ego[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # optical z forward
    via_tf = McapSource(src, pose_topic="/tf").read_log("pose")
    assert "ego pose /tf" in via_tf.description
    # base_link is chosen among the frames /tf carries, in its parent (odom), not chained to map
    np.testing.assert_allclose([f.ego_x for f in via_tf.frames], [f.ego_x for f in rec.frames], atol=1e-9)
    odom = McapSource(src, pose_topic="/tf", base_frame="odom").read_log("pose")
    np.testing.assert_allclose([f.ego_x for f in odom.frames], 100.0)
    assert np.array_equal(rec.frames[4].image(), _reference_jpeg(_jpeg(40 + 5 * 4, W, H)))
    summary = convert("mcap", src, tmp_path / "ds", options=OUT)
    assert summary.logs == 1 and validate(tmp_path / "ds") == []


def _reference_jpeg(data: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def test_ros1_tf_as_the_only_pose_topic(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    t_img, t_pose = _ms(*range(0, 1001, 100)), _ms(*range(0, 1001, 20))
    messages = [
        (
            t,
            "/cam/compressed",
            "sensor_msgs/CompressedImage",
            fmt.ros_compressed_image(t, "cam", _jpeg(k * 9, W, H), "jpeg"),
        )
        for k, t in enumerate(t_img)
    ]
    q = yaw_to_quaternion_xyzw(-0.2)
    messages += [
        (
            t,
            "/tf",
            "tf2_msgs/TFMessage",
            fmt.ros_tf_message([(t, "odom", "base_link", (3.0 * (t - T0_NS) * 1e-9, 0, 0), q)]),
        )
        for t in t_pose
    ]
    messages += [
        (
            T0_NS,
            "/tf_static",
            "tf2_msgs/TFMessage",
            fmt.ros_tf_message([(T0_NS, "base_link", "cam", (2, 0, 1), (0, 0, 0, 1))]),
        )
    ]
    _ros1_recording(src / "bag.mcap", messages)
    rec = McapSource(src).read_log("bag")
    assert "camera /cam/compressed, ego pose /tf" in rec.description
    np.testing.assert_allclose([f.ego_x for f in rec.frames], [0.3 * k for k in range(11)], atol=1e-9)
    # global (3, 0) m/s seen from a heading of -0.2 rad
    np.testing.assert_allclose([f.ego_vx for f in rec.frames[1:]], 3.0 * math.cos(0.2), atol=1e-9)
    np.testing.assert_allclose([f.ego_vy for f in rec.frames[1:]], 3.0 * math.sin(0.2), atol=1e-9)
    np.testing.assert_allclose(rec.camera.sensor2ego[:3, 3], [2, 0, 1])
    assert np.isnan(rec.camera.intrinsics).all()


# ---------------------------------------------------------------------------------------------
# H.264 CompressedVideo


def _video_recording(path: Path, units: list[bytes], fmt_: str = "h264", poses: bool = True) -> list[int]:
    t_img = _ms(*[100 * k for k in range(len(units))])
    messages = _video_stream(t_img, units, fmt_)
    if poses:
        messages += _pose_stream(_ms(*range(-100, 100 * len(units) + 1, 20)))
    _protobuf_recording(path, messages)
    return t_img


def test_video_frames_decode_from_their_keyframe_in_any_order(tmp_path):
    units = _h264(40)
    truth = _reference_decode(units)
    src = tmp_path / "src"
    src.mkdir()
    _video_recording(src / "v.mcap", units)
    frames = McapSource(src).read_log("v").frames
    assert len(frames) == 40
    order = np.random.default_rng(0).permutation(40).tolist() + [39, 38, 13, 14, 35, 0]
    for k in order:
        assert np.array_equal(frames[k].image(), truth[k]), k
    err = np.abs(truth[25].astype(int) - pattern_image(25, H, W)).mean()
    assert err < 4 and np.abs(truth[25].astype(int) - pattern_image(26, H, W)).mean() > 4 * err


def test_video_before_the_first_keyframe_is_dropped_and_without_one_skipped(tmp_path):
    units = _h264(30)
    src = tmp_path / "src"
    src.mkdir()
    _video_recording(src / "late.mcap", units[5:])  # joined mid-stream: the first keyframe is unit 12
    rec = McapSource(src).read_log("late")
    assert "7 video frames before the first keyframe dropped" in rec.description
    assert rec.frames[0].timestamp_us == _ms(700)[0] // 1000
    truth = _reference_decode(units[12:])
    assert np.array_equal(rec.frames[0].image(), truth[0]) and np.array_equal(rec.frames[9].image(), truth[9])
    _video_recording(src / "nokey.mcap", units[1:12])
    with pytest.raises(SkipLog, match="no keyframe"):
        McapSource(src).read_log("nokey")


def test_b_frames_are_refused(tmp_path):
    import fractions

    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = W, H, "yuv420p"
    ctx.time_base, ctx.framerate = fractions.Fraction(1, 10), 10
    ctx.options = {"preset": "veryfast", "x264-params": "bframes=2:b-adapt=0:threads=1"}
    units = []
    for k in range(12):
        frame = av.VideoFrame.from_ndarray(pattern_image(k, H, W), format="rgb24")
        frame.pts = k
        units += [bytes(p) for p in ctx.encode(frame)]
    units += [bytes(p) for p in ctx.encode(None)]
    assert any(h264_frame_info(u).b_frame for u in units)
    src = tmp_path / "src"
    src.mkdir()
    path = src / "b.mcap"
    _video_recording(path, units)
    with pytest.raises(DawnDataError, match="is a B-frame") as e:
        McapSource(src).read_log("b")
    assert e.value.path == str(path)


def test_a_damaged_video_frame_is_an_error_when_it_is_loaded(tmp_path):
    units = _h264(20)
    damaged = bytearray(units[14])
    damaged[len(damaged) // 2 :] = bytes(len(damaged) - len(damaged) // 2)  # the picture's second half zeroed
    units[14] = bytes(damaged)
    src = tmp_path / "src"
    src.mkdir()
    path = src / "d.mcap"
    _video_recording(path, units)
    frames = McapSource(src).read_log("d").frames
    assert frames[13].image().shape == (H, W, 3)
    with pytest.raises(DawnDataError, match="does not decode as H.264") as e:
        frames[14].image()
    assert e.value.path == str(path) and "/video" in e.value.problem
    assert frames[12].image().shape == (H, W, 3)  # a later keyframe's GOP, or an earlier one, still reads


@pytest.mark.parametrize(
    ("fmt_", "mangle", "problem"),
    [
        ("h265", None, "unsupported video format 'h265'"),
        ("vp9", None, "unsupported video format 'vp9'"),
        ("h264", "avcc", "no H.264 picture"),
    ],
)
def test_video_this_reader_cannot_decode_names_file_and_topic(tmp_path, fmt_, mangle, problem):
    units = _h264(3)
    if mangle == "avcc":  # length-prefixed NAL units (MP4 style) instead of Annex B start codes
        units = [
            len(u).to_bytes(4, "big") + u.replace(b"\x00\x00\x00\x01", b"").replace(b"\x00\x00\x01", b"")
            for u in units
        ]
    src = tmp_path / "src"
    src.mkdir()
    path = src / "odd.mcap"
    _video_recording(path, units, fmt_)
    with pytest.raises(DawnDataError, match=problem) as e:
        McapSource(src).read_log("odd")
    assert e.value.path == str(path) and "topic /video" in e.value.problem


# ---------------------------------------------------------------------------------------------
# Bad input through the command line: exit 1, one line naming the file, nothing written


def _pb_corpus(tmp_path: Path, damage=None, poses: bool = True, fmt_: str = "h264") -> tuple[Path, Path]:
    src = tmp_path / "src"
    src.mkdir()
    fmt.write(tmp_path / "good", logs=1, seconds=2.0, flavour="protobuf", image_size=(W, H))
    (tmp_path / "good" / "synth-0000-0000.mcap").rename(src / "good.mcap")
    path = src / "bad.mcap"
    units = _h264(15)
    messages = _video_stream(_ms(*range(0, 1401, 100)), units, fmt_)
    if poses:
        messages += _pose_stream(_ms(*range(-100, 1501, 20)))
    with open(path, "wb") as f:
        writer = ProtobufWriter(f, compression=CompressionType.NONE, enable_crcs=damage is None)
        for t, topic, name, fields in sorted(messages, key=lambda m: m[0]):
            writer.write_message(topic, fmt.protobuf_message(name, fields), t, t)
        writer.finish()
    if damage is not None:
        data = path.read_bytes()
        path.write_bytes(damage(data))
    return src, path


def test_cli_corrupt_protobuf_message(tmp_path):
    def damage(data: bytes) -> bytes:
        # the 30th pose message's bytes, overwritten as a failing disk would leave them
        pose = fmt.protobuf_message("foxglove.PoseInFrame", _pose_stream(_ms(*range(-100, 1501, 20)))[30][3])
        at = data.index(pose.SerializeToString())
        return data[:at] + b"\xff" * 12 + data[at + 12 :]

    src, path = _pb_corpus(tmp_path, damage)
    assert_bad_input("mcap", src, tmp_path / "out", f"{path}: topic /pose: message at log time")


def test_cli_missing_pose_topic(tmp_path):
    src, path = _pb_corpus(tmp_path, poses=False)
    assert_bad_input("mcap", src, tmp_path / "out", f"{path}: no ego pose")


def test_cli_unknown_video_format(tmp_path):
    src, path = _pb_corpus(tmp_path, fmt_="av1")
    assert_bad_input("mcap", src, tmp_path / "out", f"{path}: topic /video: video frame at log time")


def test_cli_unknown_message_encoding(tmp_path):
    import json

    src, _ = _pb_corpus(tmp_path)
    path = src / "flat.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("foxglove.CompressedVideo", "flatbuffer", b"\x00")
        cid = w.register_channel("/video", "flatbuffer", sid)
        pose_schema = json.dumps(fmt.JSON_SCHEMAS["foxglove.PoseInFrame"]).encode()
        pid = w.register_channel(
            "/pose", "json", w.register_schema("foxglove.PoseInFrame", "jsonschema", pose_schema)
        )
        w.add_message(cid, T0_NS, b"\x00\x01", T0_NS)
        w.add_message(pid, T0_NS, json.dumps(_pose_stream([T0_NS])[0][3]).encode(), T0_NS)
        w.finish()
    assert_bad_input("mcap", src, tmp_path / "out", f"{path}: topic /video: unsupported message encoding")


def test_every_flavour_converts_through_the_cli(tmp_path):
    code, text = run("synth", "mcap", "--out", tmp_path / "raw", "--logs", 4, "--seconds", 3)
    assert code == 0, text
    code, text = run(
        "convert", "mcap", "--src", tmp_path / "raw", "--out", tmp_path / "ds", "--size", "64x32"
    )
    assert code == 0, text
    ds = Dataset(tmp_path / "ds")
    assert ds.logs["num_frames"].to_list() == [6] * 4 and validate(tmp_path / "ds") == []
    described = ds.logs["description"].to_list()
    for flavour, text in zip(fmt.FLAVOURS, described):
        assert f"camera {fmt.TOPICS[flavour]['image']}, ego pose {fmt.TOPICS[flavour]['pose']}" in text
    code, text = run(
        "synth", "mcap", "--out", tmp_path / "pb", "--logs", 1, "--seconds", 2, "-O", "flavour=protobuf"
    )
    assert code == 0, text
    assert (
        McapSource(tmp_path / "pb")
        .read_log("synth-0000-0000")
        .description.startswith("camera /camera/front/video")
    )
