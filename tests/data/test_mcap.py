"""MCAP recordings: the synthetic writer's real format, the reader's topics, poses, images and errors."""

from __future__ import annotations

import base64
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from dawn_data.convert import convert
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.geometry import yaw_to_quaternion_xyzw
from dawn_data.image import resize_cover, resized_intrinsics
from dawn_data.records import Camera
from dawn_data.sources.mcap import (
    CalibrationMessage,
    ChannelDecoder,
    ImageMessage,
    McapOptions,
    McapSource,
    PoseMessage,
    TransformMessage,
    decode_image,
)
from dawn_data.synth import mcap_format as fmt
from dawn_data.synth import render
from dawn_data.synth.world import simulate_log
from dawn_data.validate import validate
from dawn_data.windows import build_index
from tests.fixtures.mcap_messages import (
    OUT,
    PROPS,
    T0_NS,
    channel_types,
    frame_ids,
    quats,
    reals,
    ros_codec,
    ros_stamps,
    stamps,
    vec3,
)
from tests.fixtures.mcap_messages import jpeg as _jpeg
from tests.fixtures.mcap_messages import ms as _ms
from tests.fixtures.mcap_messages import unit as _unit

SIZE = (256, 144)


def _world(index: int, seconds: float = 20.0):
    return simulate_log(0, index, seconds, hz=fmt.SIM_HZ)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """Four 20 s logs, one per flavour: synth-0000-0000 json, 0001 ros2, 0002 protobuf, 0003 ros1."""
    src = tmp_path_factory.mktemp("mcap") / "src"
    fmt.write(src, logs=4, seconds=20.0, seed=0, image_size=SIZE)
    return src


@pytest.fixture(scope="module")
def dataset(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap_ds") / "ds"
    summary = convert("mcap", corpus, out, options=OUT)
    return out, summary


def _small(tmp_path, flavour: str, seconds: float = 2.0, **kw):
    src = tmp_path / f"small-{flavour}"
    fmt.write(src, logs=1, seconds=seconds, flavour=flavour, image_size=(96, 54), **kw)
    return src, src / "synth-0000-0000.mcap"


def _summary(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return reader.get_header(), reader.get_summary()


def _decoded(path, topic):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        if reader.get_header().profile == "ros2":
            return [(m.message, m.decoded_message) for m in reader.iter_decoded_messages(topics=[topic])]
        return [(m, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=[topic])]


def _json_mcap(path, streams: dict[str, tuple[str, list[tuple[int, dict]]]], order: list[str] | None = None):
    """A JSON MCAP file: topic -> (foxglove schema name, [(log_time_ns, message dict)])."""
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="test")
        ids = {}
        for topic in order or list(streams):
            name = streams[topic][0]
            sid = w.register_schema(name, "jsonschema", json.dumps(fmt.JSON_SCHEMAS[name]).encode())
            ids[topic] = w.register_channel(topic, "json", sid)
        msgs = sorted(
            ((t, topic, m) for topic, (_, ms) in streams.items() for t, m in ms), key=lambda x: x[:2]
        )
        for t, topic, m in msgs:
            w.add_message(ids[topic], t, json.dumps(m).encode(), t)
        w.finish()


def _poses(
    t_ns: list[int], x0: float = 0.0, speed: float = 5.0, frame: str = "map"
) -> list[tuple[int, dict]]:
    return [
        (
            t,
            fmt.json_pose_in_frame(
                t, frame, (x0 + speed * (t - T0_NS) * 1e-9, 2.0, 0.0), yaw_to_quaternion_xyzw(0.0)
            ),
        )
        for t in t_ns
    ]


def _images(t_ns: list[int]) -> list[tuple[int, dict]]:
    return [(t, fmt.json_compressed_image(t, "cam", _jpeg(40 + 10 * k))) for k, t in enumerate(t_ns)]


# ---------------------------------------------------------------------------------------------
# The writer


def test_writer_produces_both_flavours_in_the_real_format(tmp_path):
    src = tmp_path / "src"
    seconds = 3.0
    fmt.write(src, logs=2, seconds=seconds, image_size=(160, 90))
    assert sorted(p.name for p in src.iterdir()) == ["synth-0000-0000.mcap", "synth-0000-0001.mcap"]
    expect = {
        "synth-0000-0000.mcap": ("", "json", "jsonschema", fmt.TOPICS["json"], fmt._JSON_TYPES),
        "synth-0000-0001.mcap": ("ros2", "cdr", "ros2msg", fmt.TOPICS["ros2"], fmt._ROS2_TYPES),
    }
    for name, (profile, enc, schema_enc, topics, types) in expect.items():
        path = src / name
        header, summary = _summary(path)
        assert header.profile == profile
        got = channel_types(summary)
        assert got == {topics[k]: (types[k], enc, schema_enc) for k in topics}
        counts = {summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
        # camera at 10 Hz from 30 ms; odometry at 50 Hz from 100 ms; one static transform
        assert counts[topics["image"]] == counts[topics["calibration"]] == 30
        assert counts[topics["pose"]] == (int(seconds * fmt.SIM_HZ) - fmt.POSE_START) // fmt.POSE_EVERY
        assert counts[topics["tf_static"]] == 1
        with open(path, "rb") as f:
            chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
        assert len(chunks) == len(summary.chunk_indexes) > 0
        assert all(c.compression == "zstd" and c.uncompressed_crc != 0 for c in chunks)

    world = _world(0, seconds)
    json_path = src / "synth-0000-0000.mcap"
    schema = json.loads(
        next(s for s in _summary(json_path)[1].schemas.values() if s.name.endswith("Image")).data
    )
    assert schema["properties"]["data"]["contentEncoding"] == "base64"
    assert set(schema["properties"]) == {"timestamp", "frame_id", "data", "format"}
    images = _decoded(json_path, "/camera/front/compressed")
    for m, obj in images:
        stamp = obj["timestamp"]["sec"] * 10**9 + obj["timestamp"]["nsec"]
        assert (
            18e6 <= m.log_time - stamp < 24e6 and stamp < m.publish_time < m.log_time
        )  # receipt after capture
        assert obj["format"] == "jpeg" and obj["frame_id"] == "camera_front"
    data = base64.b64decode(images[0][1]["data"])
    assert data[:2] == b"\xff\xd8" and cv2.imdecode(np.frombuffer(data, np.uint8), 1).shape == (90, 160, 3)
    stamps = np.array([o["timestamp"]["sec"] * 10**9 + o["timestamp"]["nsec"] for _, o in images])
    assert np.all(np.abs(np.diff(stamps) - 100e6) <= 20e6)  # 10 Hz with +-10 ms trigger jitter
    for m, obj in _decoded(json_path, "/ego/pose")[:20]:
        stamp = obj["timestamp"]["sec"] * 10**9 + obj["timestamp"]["nsec"]
        i = int(np.flatnonzero(world.t_us * 1000 == stamp)[0])
        assert obj["frame_id"] == "map" and 1e6 <= m.log_time - stamp < 3e6
        assert obj["pose"]["position"]["x"] == pytest.approx(world.ego[i, 0], abs=1e-9)
        q = obj["pose"]["orientation"]
        assert 2 * math.atan2(q["z"], q["w"]) == pytest.approx(world.ego[i, 3], abs=1e-9)
    cal = _decoded(json_path, "/camera/front/calibration")[0][1]
    assert (cal["width"], cal["height"]) == (160, 90) and len(cal["K"]) == 9 and len(cal["P"]) == 12

    ros_path = src / "synth-0000-0001.mcap"
    schemas = {s.name: s.data.decode() for s in _summary(ros_path)[1].schemas.values()}
    assert "uint8[] data" in schemas["sensor_msgs/msg/CompressedImage"]
    assert "MSG: std_msgs/Header" in schemas["nav_msgs/msg/Odometry"]
    assert "geometry_msgs/TwistWithCovariance twist" in schemas["nav_msgs/msg/Odometry"]
    world = _world(1, seconds)
    odom = _decoded(ros_path, "/odom")
    for m, msg in odom[:20]:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        i = int(np.flatnonzero(world.t_us * 1000 == stamp)[0])
        assert msg.header.frame_id == "map" and msg.child_frame_id == "base_link"
        assert msg.pose.pose.position.y == pytest.approx(world.ego[i, 1], abs=1e-9)
        assert msg.twist.twist.linear.x == pytest.approx(world.ego[i, 4], abs=1e-9)  # ego frame
        assert msg.twist.twist.angular.z == pytest.approx(world.ego[i, 8], abs=1e-9)
        assert len(msg.pose.covariance) == 36 and m.log_time > stamp
    image = _decoded(ros_path, "/camera/front/image_raw/compressed")[0][1]
    assert image.format == "rgb8; jpeg compressed bgr8" and image.data[:2] == b"\xff\xd8"
    tf = _decoded(ros_path, "/tf_static")[0][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("base_link", "camera_front")
    info = _decoded(ros_path, "/camera/front/camera_info")[0][1]
    assert (info.width, info.height, info.distortion_model) == (160, 90, "plumb_bob")


def test_writer_is_deterministic_and_atomic(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 3), (b, 3), (c, 4)):
        fmt.write(out, logs=4, seconds=1.0, seed=seed, image_size=(64, 36))  # every flavour
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    assert all((a / n).read_bytes() == (b / n).read_bytes() for n in names)
    assert all(
        (a / n).read_bytes() != (c / n.replace("synth-0003", "synth-0004")).read_bytes() for n in names
    )
    # a failing write leaves the previous corpus untouched and no temporary folder behind
    with pytest.raises(ValueError):
        fmt.write(a, logs=1, seconds=1.0, flavour="ros3")
    with pytest.raises(ValueError):
        fmt.write(a, logs=1, seconds=1.0, image_size=(64, 36), compression="brotli")
    assert sorted(p.name for p in a.iterdir()) == names
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]


# ---------------------------------------------------------------------------------------------
# Round trip and ground truth


def test_synth_convert_index_validate_round_trip(dataset):
    out, summary = dataset
    assert summary.logs == 4 and summary.skipped == {} and summary.gaps == 0
    ds = Dataset(out)
    assert ds.log_ids == [f"synth-0000-000{i}" for i in range(4)]
    build_index(ds, history=4, future=12, stride=1)
    assert validate(out) == []
    # 10 Hz camera minus the one image before odometry starts -> 2 Hz over 20 s
    assert ds.logs["num_frames"].to_list() == [40] * 4
    assert len(ds.windows(4, 12, 1)) == 4 * (40 - 4 - 12 + 1)
    for row in ds.logs.iter_rows(named=True):
        assert row["source"] == "mcap" and row["split"] == "train" and row["resample_gaps"] == 0
        assert (
            "1 of 200 images without a pose (with a velocity) at most 0.5 s before them dropped"
            in (row["description"])
        )
        assert row["date"] == "2018-06-26"
    frames = ds.frames()
    for col in ("agents", "driving_command", "caption"):
        assert frames[col].null_count() == len(frames)
    first = frames.group_by("log_id", maintain_order=True).first()["source_token"].to_list()
    assert [t.split("@")[0] for t in first] == [fmt.TOPICS[f]["image"] for f in fmt.FLAVOURS]
    described = ds.logs["description"].to_list()
    assert "ego pose /tf" in described[2] and "ego pose /odom" in described[3]


def test_ego_poses_match_ground_truth_over_20s(dataset):
    out, _ = dataset
    ds = Dataset(out)
    worst = {}
    for index, log_id in enumerate(ds.log_ids):
        fr = ds.frames(log_id=log_id).sort("frame_index")
        world = _world(index)
        t = fr["timestamp_us"].to_numpy()
        i = np.searchsorted(world.t_us, t)
        assert np.array_equal(world.t_us[i], t)  # every frame is stamped on the world's time grid
        assert (t[-1] - t[0]) / 1e6 > 19.0
        err = np.hypot(fr["ego_x"].to_numpy() - world.ego[i, 0], fr["ego_y"].to_numpy() - world.ego[i, 1])
        yaw_err = np.angle(np.exp(1j * (fr["ego_yaw"].to_numpy() - world.ego[i, 3])))
        worst[log_id] = err.max()
        assert err.max() < 0.05
        assert np.abs(yaw_err).max() < 1e-3
        assert np.abs(fr["ego_z"].to_numpy()).max() < 1e-9
        # json, protobuf: causal derivatives of the 50 Hz poses (the first frame's pose is the
        # stream's second: a velocity, no acceleration yet); ros2, ros1: the odometry twist. All are
        # those of the latest pose before the image (10-30 ms earlier), dead-reckoned to it.
        tol = {"ego_vx": 0.01, "ego_vy": 0.01, "ego_yaw_rate": 1e-3, "ego_ax": 0.5, "ego_ay": 0.1}
        if fmt.FLAVOURS[index] in ("ros2", "ros1"):
            tol.update(ego_vx=2e-3, ego_vy=2e-3, ego_ax=0.1, ego_ay=0.05)
        else:
            assert fr["ego_ax"][0] is None and fr["ego_ax"].null_count() == 1
        for col, j in (("ego_vx", 4), ("ego_vy", 5), ("ego_ax", 6), ("ego_ay", 7), ("ego_yaw_rate", 8)):
            got = fr[col].cast(pl.Float64).fill_null(np.nan).to_numpy()
            ok = ~np.isnan(got)
            assert np.abs(got[ok] - world.ego[i[ok], j]).max() < tol[col], col
    assert max(worst.values()) < 0.002  # dead reckoning over 10-30 ms is far inside the 5 cm budget


def test_camera_calibration_extrinsics_and_pixels(dataset):
    out, _ = dataset
    ds = Dataset(out)
    cam = render.front_camera(*SIZE, hfov_deg=fmt.HFOV_DEG)
    for index, log_id in enumerate(ds.log_ids):
        K, sensor2ego = ds.camera(log_id)
        np.testing.assert_allclose(K, resized_intrinsics(cam.intrinsics, *SIZE, OUT.width, OUT.height))
        np.testing.assert_allclose(sensor2ego, cam.sensor2ego, atol=1e-12)
        fr = ds.frames(log_id=log_id).sort("frame_index")
        world = _world(index)
        for k in (3, 25):
            i = int(np.searchsorted(world.t_us, fr["timestamp_us"][k]))
            expect = resize_cover(render.render(world, i, cam), OUT.width, OUT.height).astype(int)
            got = ds.read_video(log_id, [k])[0].astype(int)
            err = np.abs(got - expect).mean()
            assert err < 6
            assert np.abs(got - expect[..., ::-1]).mean() > 3 * err  # RGB, not BGR


@pytest.mark.parametrize("log", ["synth-0000-0001", "synth-0000-0002"], ids=["jpeg", "h264"])
def test_images_load_in_any_order(corpus, log):
    rec = McapSource(corpus).read_log(log)
    frames = rec.frames
    forward = [frames[k].image() for k in (0, 7, 150)]
    backward = [frames[k].image() for k in (150, 7, 0)][::-1]
    for a, b in zip(forward, backward):
        assert np.array_equal(a, b)
    assert not np.array_equal(forward[0], forward[2])
    assert forward[0].shape == (SIZE[1], SIZE[0], 3)


# ---------------------------------------------------------------------------------------------
# Options


def test_topic_options_select_and_refuse(tmp_path):
    src, path = _small(tmp_path, "json")
    default = McapSource(src).read_log("synth-0000-0000")
    explicit = McapSource(src, image_topic="/camera/front/compressed", pose_topic="/ego/pose").read_log(
        "synth-0000-0000"
    )
    assert [f.ego_x for f in explicit.frames] == [f.ego_x for f in default.frames]
    with pytest.raises(DawnDataError) as e:
        McapSource(src, image_topic="/camera/rear").read_log("synth-0000-0000")
    assert e.value.path == str(path)
    for topic in fmt.TOPICS["json"].values():
        assert topic in e.value.problem
    with pytest.raises(DawnDataError, match="expected CompressedImage"):
        McapSource(src, image_topic="/ego/pose").read_log("synth-0000-0000")
    with pytest.raises(DawnDataError, match="no topic '/odom'"):
        McapSource(src, pose_topic="/odom").read_log("synth-0000-0000")
    with pytest.raises(DawnDataError, match="unknown mcap option"):
        McapSource(src, image_tpoic="/x")
    with pytest.raises(DawnDataError, match="validate_crc must be true or false"):
        McapSource(src, validate_crc="maybe")
    with pytest.raises(DawnDataError, match="velocity=twist"):
        McapSource(src, velocity="twist").read_log("synth-0000-0000")


def test_option_strings_are_parsed(tmp_path):
    opts = McapOptions.parse({"validate_crc": "FALSE", "velocity": "Poses", "timestamp": "log"}, tmp_path)
    assert opts.validate_crc is False and opts.velocity == "poses" and opts.timestamp == "log"
    assert McapOptions.parse({"validate_crc": "1"}, tmp_path).validate_crc is True
    assert McapOptions.parse({}, tmp_path) == McapOptions()
    with pytest.raises(DawnDataError):
        McapOptions.parse({"split": "holdout"}, tmp_path)


def test_velocity_and_timestamp_options(tmp_path):
    src, _ = _small(tmp_path, "ros2", seconds=3.0)
    world = _world(0, 3.0)
    twist = McapSource(src).read_log("synth-0000-0000").frames
    poses = McapSource(src, velocity="poses").read_log("synth-0000-0000").frames
    i = np.searchsorted(world.t_us, [f.timestamp_us for f in twist])
    vx_twist = np.array([f.ego_vx for f in twist])
    vx_poses = np.array([f.ego_vx for f in poses])
    assert np.abs(vx_twist - world.ego[i, 4]).max() < 1e-3
    assert np.abs(vx_poses - world.ego[i, 4]).max() < 0.02 and not np.array_equal(vx_poses, vx_twist)
    logged = McapSource(src, timestamp="log").read_log("synth-0000-0000").frames
    assert len(logged) == len(twist)
    for f in logged:
        log_time = int(f.source_token.rsplit("@", 1)[1])
        assert f.timestamp_us == log_time // 1000
    # receive times: the camera's 18-24 ms latency, less odometry's 1-3 ms, moves each pose along the path
    shift = np.hypot(
        np.array([f.ego_x for f in logged]) - [f.ego_x for f in twist],
        np.array([f.ego_y for f in logged]) - [f.ego_y for f in twist],
    )
    assert np.all((shift / vx_twist > 0.014) & (shift / vx_twist < 0.024))


def test_default_pose_topic_skips_static_transforms_and_picks_base_frame(tmp_path):
    t_img = _ms(100, 200, 300)
    t_pose = _ms(*range(0, 401, 20))

    def transforms(child, x0):
        return [
            (t, fmt.json_frame_transform(t, "odom", child, (x0 + (t - T0_NS) * 1e-9, 0.0, 0.0), (0, 0, 0, 1)))
            for t in t_pose
        ]

    static = [(T0_NS, fmt.json_frame_transform(T0_NS, "base_link", "cam", (1.0, 0, 1.5), (0, 0, 0, 1)))]
    src = tmp_path / "src"
    src.mkdir()
    _json_mcap(
        src / "tf.mcap",
        {
            "/tf_static": ("foxglove.FrameTransform", static),
            "/tf": ("foxglove.FrameTransform", transforms("base_link", 10.0) + transforms("trailer", -5.0)),
            "/cam": ("foxglove.CompressedImage", _images(t_img)),
        },
    )
    rec = McapSource(src).read_log("tf")
    assert "ego pose /tf" in rec.description
    assert [round(f.ego_x, 9) for f in rec.frames] == [10.1, 10.2, 10.3]
    trailer = McapSource(src, base_frame="trailer").read_log("tf")
    assert [round(f.ego_x, 9) for f in trailer.frames] == [-4.9, -4.8, -4.7]
    # no calibration: intrinsics unknown, never guessed; the static chain cam -> base_link is used
    assert np.isnan(rec.camera.intrinsics).all() and "no camera calibration" in rec.description
    np.testing.assert_allclose(rec.camera.sensor2ego[:3, 3], [1.0, 0.0, 1.5])
    assert np.isnan(trailer.camera.sensor2ego).all()  # the chain from cam never reaches "trailer"
    with pytest.raises(DawnDataError, match="no poses of base_frame 'axle'"):
        McapSource(src, base_frame="axle").read_log("tf")


def test_the_pose_at_an_image_is_the_latest_before_it_dead_reckoned(tmp_path):
    t_pose = _ms(0, 100, 200)
    yaws = [3.0, -3.0, -2.9]  # +0.283 rad through +-pi, then +0.1
    poses = [
        (t, fmt.json_pose_in_frame(t, "map", (10.0 * k, -4.0 * k, 0.5), yaw_to_quaternion_xyzw(y)))
        for k, (t, y) in enumerate(zip(t_pose, yaws))
    ]
    src = tmp_path / "src"
    src.mkdir()
    images = _images(_ms(-50, 25, 150, 200, 250))
    _json_mcap(
        src / "r.mcap", {"/cam": ("foxglove.CompressedImage", images), "/p": ("foxglove.PoseInFrame", poses)}
    )
    rec = McapSource(src).read_log("r")
    f = rec.frames
    # -50 ms has no pose before it; 25 ms only the first pose, which has no velocity yet
    assert [x.timestamp_us for x in f] == [(T0_NS + ms * 10**6) // 1000 for ms in (150, 200, 250)]
    assert "2 of 5 images without a pose" in rec.description
    d = 2 * math.pi - 6.0  # the short way round from 3.0 to -3.0
    # at 150 ms: the pose at 100 ms with its backward difference, global (100, -40) m/s and d / 0.1
    # rad/s, advanced 50 ms along the arc's mean heading
    rate = d / 0.1
    step = np.array([100.0, -40.0]) * 0.05
    turn = rate * 0.025
    moved = [
        math.cos(turn) * step[0] - math.sin(turn) * step[1],
        math.sin(turn) * step[0] + math.cos(turn) * step[1],
    ]
    assert (f[0].ego_x, f[0].ego_y, f[0].ego_z) == pytest.approx((10.0 + moved[0], -4.0 + moved[1], 0.5))
    assert f[0].ego_yaw == pytest.approx(math.remainder(3.0 + d + rate * 0.05, 2 * math.pi))
    assert f[0].ego_yaw_rate == pytest.approx(rate)
    assert f[0].ego_ax is None  # two poses: a velocity, no acceleration yet
    vx = 100 * math.cos(3.0 + d) - 40 * math.sin(3.0 + d)  # global velocity seen from the heading at 100 ms
    vy = -100 * math.sin(3.0 + d) - 40 * math.cos(3.0 + d)
    assert (f[0].ego_vx, f[0].ego_vy) == pytest.approx((vx, vy))
    # at 200 ms exactly on a pose: the pose itself; the rate uses the three poses up to it
    assert (f[1].ego_x, f[1].ego_y) == pytest.approx((20.0, -8.0)) and f[1].ego_yaw == pytest.approx(-2.9)
    unwrapped = np.array([3.0, 3.0 + d, 3.0 + d + 0.1])
    expected = np.polyder(np.polyfit([0.0, 0.1, 0.2], unwrapped, 2))
    assert f[1].ego_yaw_rate == pytest.approx(np.polyval(expected, 0.2))
    # a frame uses nothing stamped after it: the recording without the last pose gives frame 0 alike
    short = tmp_path / "short"
    short.mkdir()
    _json_mcap(
        short / "r.mcap",
        {"/cam": ("foxglove.CompressedImage", images[:3]), "/p": ("foxglove.PoseInFrame", poses[:2])},
    )
    g = McapSource(short).read_log("r").frames
    assert len(g) == 1 and (g[0].ego_x, g[0].ego_vx, g[0].ego_yaw) == (f[0].ego_x, f[0].ego_vx, f[0].ego_yaw)


# ---------------------------------------------------------------------------------------------
# Bad input


def test_truncated_recording_names_the_file(tmp_path):
    src, path = _small(tmp_path, "json")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(DawnDataError) as e:
        McapSource(src).read_log("synth-0000-0000")
    assert e.value.path == str(path)


def test_flipped_byte_in_a_chunk_fails_the_crc(tmp_path):
    src, path = _small(tmp_path, "json")
    _, summary = _summary(path)
    chunk = max(summary.chunk_indexes, key=lambda c: c.compressed_size)
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(DawnDataError) as e:
        McapSource(src).read_log("synth-0000-0000")
    assert e.value.path == str(path)


def test_crc_catches_what_the_decoder_cannot(tmp_path):
    # uncompressed CDR: a flipped byte inside the second JPEG still decodes, only the chunk CRC knows
    src, path = _small(tmp_path, "ros2", compression="none")
    data = bytearray(path.read_bytes())
    first = data.index(b"\xff\xd8\xff")
    second = data.index(b"\xff\xd8\xff", first + 3)
    pos = second + 600
    assert data[pos] not in (0xFF, 0xFE)
    data[pos] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DawnDataError, match="CRC") as e:
        McapSource(src).read_log("synth-0000-0000")
    assert e.value.path == str(path)
    rec = McapSource(src, validate_crc="false").read_log("synth-0000-0000")
    assert rec.frames[0].image().shape == (54, 96, 3)


def _without_summary(path, out):
    """Copy a recording with no summary section and no indexes, as a streaming recorder may leave it."""
    with open(path, "rb") as f, open(out, "wb") as g:
        r = make_reader(f)
        w = McapWriter(
            g, index_types=IndexType.NONE, repeat_schemas=False, repeat_channels=False, use_statistics=False,
            use_summary_offsets=False,
        )  # fmt: skip
        w.start(profile=r.get_header().profile)
        s = r.get_summary()
        sid = {k: w.register_schema(v.name, v.encoding, v.data) for k, v in s.schemas.items()}
        cid = {
            k: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id])
            for k, c in s.channels.items()
        }
        for _, c, m in r.iter_messages(log_time_order=False):
            w.add_message(cid[c.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


@pytest.mark.parametrize("flavour", fmt.FLAVOURS)
def test_recordings_without_summary_read_the_same_and_keep_crc_checks(tmp_path, flavour):
    src, path = _small(tmp_path, flavour)
    flat = src / "flat.mcap"
    _without_summary(path, flat)
    assert _summary(flat)[1] is None
    a, b = McapSource(src).read_log("synth-0000-0000"), McapSource(src).read_log("flat")
    assert [(f.timestamp_us, f.ego_x, f.ego_vx) for f in a.frames] == [
        (f.timestamp_us, f.ego_x, f.ego_vx) for f in b.frames
    ]
    assert all(np.array_equal(x.image(), y.image()) for x, y in zip(a.frames[::6], b.frames[::6]))
    np.testing.assert_array_equal(a.camera.intrinsics, b.camera.intrinsics)
    data = bytearray(flat.read_bytes())
    data[len(data) // 2] ^= 0x10
    flat.write_bytes(bytes(data))
    with pytest.raises(DawnDataError) as e:
        McapSource(src).read_log("flat")
    assert e.value.path == str(flat)


@pytest.mark.parametrize(
    "message_encoding,schema_encoding",
    [
        ("flatbuffer", "flatbuffer"),
        ("json", "x-unheard-of"),
        ("cdr", "ros2idl"),
        ("protobuf", "jsonschema"),
        ("ros1", "ros2msg"),
        ("cdr", "ros1msg"),
    ],
)
def test_unknown_encodings_name_file_and_topic(tmp_path, message_encoding, schema_encoding):
    path = tmp_path / "odd.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", schema_encoding, b"opaque")
        cid = w.register_channel("/camera/odd", message_encoding, sid)
        psid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        pcid = w.register_channel("/pose", "json", psid)
        w.add_message(cid, T0_NS, b"\x00\x01", T0_NS)
        w.add_message(pcid, T0_NS, json.dumps(_poses([T0_NS])[0][1]).encode(), T0_NS)
        w.finish()
    with pytest.raises(DawnDataError) as e:
        McapSource(tmp_path).read_log("odd")
    assert e.value.path == str(path)
    assert "/camera/odd" in e.value.problem and repr(schema_encoding) in e.value.problem


def test_empty_recordings_are_skipped_while_the_rest_converts(tmp_path):
    src, _ = _small(tmp_path, "json")
    for name, channel in (("empty", False), ("silent", True)):
        with open(src / f"{name}.mcap", "wb") as f:
            w = McapWriter(f)
            w.start()
            if channel:
                sid = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
                w.register_channel("/cam", "json", sid)
            w.finish()
        with pytest.raises(SkipLog, match="empty"):
            McapSource(src).read_log(name)
    summary = convert("mcap", src, tmp_path / "ds", options=OUT)
    assert summary.logs == 1 and set(summary.skipped) == {"empty", "silent"}
    assert validate(tmp_path / "ds") == []


def test_images_outside_the_pose_stream_skip_the_log(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    _json_mcap(
        src / "late.mcap",
        {
            "/cam": ("foxglove.CompressedImage", _images(_ms(0, 100))),
            "/p": ("foxglove.PoseInFrame", _poses(_ms(500, 600))),
        },
    )
    with pytest.raises(SkipLog, match="no image has a pose before it"):
        McapSource(src).read_log("late")


def test_missing_pose_topic_and_mixed_pose_frames_are_errors(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    _json_mcap(src / "nopose.mcap", {"/cam": ("foxglove.CompressedImage", _images(_ms(0, 100)))})
    with pytest.raises(DawnDataError, match="no ego pose") as e:
        McapSource(src).read_log("nopose")
    assert "topics: /cam (foxglove.CompressedImage)" in e.value.problem
    poses = _poses(_ms(0, 50)) + _poses(_ms(100, 150), frame="odom")
    _json_mcap(
        src / "mixed.mcap",
        {"/cam": ("foxglove.CompressedImage", _images(_ms(25))), "/p": ("foxglove.PoseInFrame", poses)},
    )
    with pytest.raises(DawnDataError, match="several frames"):
        McapSource(src).read_log("mixed")


def test_a_corrupt_image_is_an_error_when_it_is_loaded(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    images = _images(_ms(0, 100))
    images[1][1]["data"] = base64.b64encode(_jpeg()[:-40]).decode()
    _json_mcap(
        src / "cut.mcap",
        {
            "/cam": ("foxglove.CompressedImage", images),
            "/p": ("foxglove.PoseInFrame", _poses(_ms(0, 50, 100))),
        },
    )
    rec = McapSource(src).read_log("cut")
    assert rec.frames[0].image().shape == (16, 32, 3)
    with pytest.raises(DawnDataError, match="not a complete JPEG") as e:
        rec.frames[1].image()
    assert e.value.path.endswith("cut.mcap")


# ---------------------------------------------------------------------------------------------
# Property tests: every message format the reader parses


def _json_decoder(name: str) -> ChannelDecoder:
    schema = Schema(id=1, name=name, encoding="jsonschema", data=json.dumps(fmt.JSON_SCHEMAS[name]).encode())
    return ChannelDecoder(
        Path("rec.mcap"), Channel(id=1, topic="/t", message_encoding="json", schema_id=1, metadata={}), schema
    )


def _cdr(name: str, message: dict) -> tuple[ChannelDecoder, bytes]:
    return ros_codec("cdr", name, message)


@PROPS
@given(stamp=stamps, frame=frame_ids, data=st.binary(max_size=64), fmt_=st.sampled_from(["jpeg", "png"]))
def test_json_image_round_trip(stamp, frame, data, fmt_):
    got = _json_decoder("foxglove.CompressedImage")(
        json.dumps(fmt.json_compressed_image(stamp, frame, data, fmt_))
    )
    assert got == ImageMessage(stamp, frame, fmt_, data)


@PROPS
@given(stamp=stamps, frame=frame_ids, p=vec3, q=quats)
def test_json_pose_and_transform_round_trip(stamp, frame, p, q):
    got = _json_decoder("foxglove.PoseInFrame")(json.dumps(fmt.json_pose_in_frame(stamp, frame, p, q)))
    assert (got.stamp_ns, got.frame_id, got.child_frame_id, got.linear) == (stamp, frame, None, None)
    assert got.position == p and got.orientation == pytest.approx(_unit(q))
    got = _json_decoder("foxglove.FrameTransform")(
        json.dumps(fmt.json_frame_transform(stamp, frame, "b", p, q))
    )
    assert isinstance(got, TransformMessage) and (got.parent, got.child, got.translation) == (frame, "b", p)


@PROPS
@given(
    stamp=ros_stamps,
    w=st.integers(1, 8000),
    h=st.integers(1, 8000),
    k=st.lists(reals, min_size=9, max_size=9),
)
def test_json_and_ros_calibration_round_trip(stamp, w, h, k):
    cam = Camera("c", w, h, np.array(k).reshape(3, 3), np.eye(4))
    expect = CalibrationMessage(stamp, "cam", w, h, tuple(k))
    assert (
        _json_decoder("foxglove.CameraCalibration")(
            json.dumps(fmt.json_camera_calibration(stamp, "cam", cam))
        )
        == expect
    )
    decoder, data = _cdr("sensor_msgs/msg/CameraInfo", fmt.ros_camera_info(stamp, "cam", cam))
    assert decoder(data) == expect


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
@PROPS
@given(stamp=ros_stamps, frame=frame_ids, p=vec3, q=quats, lin=vec3, ang=vec3)
def test_ros_pose_messages_round_trip(encoding, stamp, frame, p, q, lin, ang):
    odometry = fmt.ros_odometry(stamp, frame, "base_link", p, q, lin, ang)
    decoder, data = ros_codec(encoding, "nav_msgs/msg/Odometry", odometry, seq=7)
    got = decoder(data)
    assert (got.stamp_ns, got.frame_id, got.child_frame_id, got.position) == (stamp, frame, "base_link", p)
    assert (got.linear, got.angular) == (lin, ang) and got.orientation == pytest.approx(_unit(q))
    pose = fmt.ros_pose_stamped(stamp, frame, p, q)
    decoder, data = ros_codec(encoding, "geometry_msgs/msg/PoseStamped", pose)
    got = decoder(data)
    assert isinstance(got, PoseMessage) and (got.stamp_ns, got.position, got.linear) == (stamp, p, None)
    tf = fmt.ros_tf_message([(stamp, frame, "c", p, q)] * 2)
    decoder, data = ros_codec(encoding, "tf2_msgs/msg/TFMessage", tf)
    assert [(t.stamp_ns, t.parent, t.child, t.translation) for t in decoder(data)] == [
        (stamp, frame, "c", p)
    ] * 2


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
@PROPS
@given(stamp=ros_stamps, frame=frame_ids, data=st.binary(max_size=64), fmt_=st.text(max_size=12))
def test_ros_image_round_trip(encoding, stamp, frame, data, fmt_):
    image = fmt.ros_compressed_image(stamp, frame, data, fmt_)
    decoder, payload = ros_codec(encoding, "sensor_msgs/msg/CompressedImage", image)
    assert decoder(payload) == ImageMessage(stamp, frame, fmt_, data)


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield path + (k,), v
            yield from _leaves(v, path + (k,))


_VALID = {
    "foxglove.CompressedImage": fmt.json_compressed_image(T0_NS, "cam", _jpeg()),
    "foxglove.PoseInFrame": fmt.json_pose_in_frame(T0_NS, "map", (1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8)),
    "foxglove.FrameTransform": fmt.json_frame_transform(
        T0_NS, "a", "b", (1.0, 2.0, 3.0), (0.0, 0.0, 0.6, 0.8)
    ),
    "foxglove.CameraCalibration": fmt.json_camera_calibration(
        T0_NS, "cam", Camera("c", 64, 32, np.eye(3), np.eye(4))
    ),
}
# fields every reader of the message needs; deleting or retyping any of them must be refused
_REQUIRED = {
    name: [p for p, _ in _leaves(msg) if p[0] not in ("distortion_model", "D", "R", "P")]
    for name, msg in _VALID.items()
}
wrong_types = st.one_of(
    st.none(),
    st.booleans(),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=1),
)


def _without(msg, path, value=None, delete=True):
    out = json.loads(json.dumps(msg))
    node = out
    for k in path[:-1]:
        node = node[k]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


@PROPS
@given(data=st.data(), name=st.sampled_from(sorted(_VALID)), delete=st.booleans())
def test_json_records_missing_or_mistyped_fields_are_refused(data, name, delete):
    path = data.draw(st.sampled_from(_REQUIRED[name]))
    value = data.draw(wrong_types)
    bad = _without(_VALID[name], path, value, delete)
    with pytest.raises(DawnDataError) as e:
        _json_decoder(name)(json.dumps(bad), 42)
    assert e.value.path == "rec.mcap" and "topic /t" in e.value.problem and "42" in e.value.problem


@PROPS
@given(
    name=st.sampled_from(sorted(_VALID)),
    payload=st.one_of(st.binary(max_size=80), st.text(max_size=40).map(str.encode)),
)
def test_json_garbage_is_refused_with_dawn_data_error_only(name, payload):
    try:
        _json_decoder(name)(payload)
    except DawnDataError:
        pass


@PROPS
@given(
    name=st.sampled_from(sorted(fmt.ROS2_DEFINITIONS)),
    payload=st.binary(max_size=120),
    cut=st.floats(0, 0.99),
)
def test_cdr_garbage_and_truncation_are_refused_with_dawn_data_error_only(name, payload, cut):
    sample = {
        "sensor_msgs/msg/CompressedImage": fmt.ros_compressed_image(T0_NS, "c", b"abc", "jpeg"),
        "sensor_msgs/msg/CameraInfo": fmt.ros_camera_info(
            T0_NS, "c", Camera("c", 4, 2, np.eye(3), np.eye(4))
        ),
        "nav_msgs/msg/Odometry": fmt.ros_odometry(
            T0_NS, "m", "b", (1, 2, 3), (0, 0, 0, 1), (1, 0, 0), (0, 0, 1)
        ),
        "geometry_msgs/msg/PoseStamped": fmt.ros_pose_stamped(T0_NS, "m", (1, 2, 3), (0, 0, 0, 1)),
        "geometry_msgs/msg/PoseWithCovarianceStamped": {"header": fmt.ros_header(T0_NS, "m"), "pose": {}},
        "tf2_msgs/msg/TFMessage": fmt.ros_tf_message([(T0_NS, "a", "b", (1, 2, 3), (0, 0, 0, 1))]),
    }[name]
    decoder, valid = _cdr(name, sample)
    try:
        decoder(payload)
    except DawnDataError:
        pass
    if name != "sensor_msgs/msg/CompressedImage":  # its last field is a byte string: a cut only shortens it
        with pytest.raises(DawnDataError):
            decoder(valid[: int(len(valid) * cut)])


@PROPS
@given(payload=st.binary(max_size=200), fmt_=st.sampled_from(["jpeg", "png", "h264"]))
def test_image_payloads_that_do_not_decode_are_refused(payload, fmt_):
    with pytest.raises(DawnDataError):
        decode_image(ImageMessage(0, "c", fmt_, payload), Path("r.mcap"), "/t", 0)


def test_unknown_schema_types_are_refused():
    with pytest.raises(DawnDataError, match="not a message type this reader knows"):
        ChannelDecoder(
            Path("r.mcap"),
            Channel(id=1, topic="/t", message_encoding="json", schema_id=1, metadata={}),
            Schema(id=1, name="acme.Lidar", encoding="jsonschema", data=b"{}"),
        )
    with pytest.raises(DawnDataError, match="does not parse"):
        ChannelDecoder(
            Path("r.mcap"),
            Channel(id=1, topic="/t", message_encoding="cdr", schema_id=1, metadata={}),
            Schema(id=1, name="nav_msgs/msg/Odometry", encoding="ros2msg", data=b"@@ nonsense"),
        )


def test_list_logs_finds_nested_recordings_with_safe_ids(tmp_path):
    src, path = _small(tmp_path, "json", seconds=1.0)
    (src / "day 2").mkdir()
    shutil.copy(path, src / "day 2" / "run#1.mcap")
    source = McapSource(src)
    assert source.list_logs() == ["day 2/run#1", "synth-0000-0000"]
    assert source.read_log("day 2/run#1").log_id == "day_2__run_1"
