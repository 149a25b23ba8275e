"""The procedural world written as MCAP recordings: one `LOG.mcap` file per log, in four flavours.

`json`: Foxglove messages, JSON-encoded with jsonschema schemas (profile ""):
  /camera/front/compressed    foxglove.CompressedImage    (base64 JPEG, 10 Hz)
  /camera/front/calibration   foxglove.CameraCalibration  (with every image)
  /ego/pose                   foxglove.PoseInFrame        (base_link in the map frame, 50 Hz)
  /tf_static                  foxglove.FrameTransform     (base_link -> camera_front, once)
`ros2`: ROS 2 messages, CDR-encoded with their ros2msg definitions (profile "ros2"), as a
rosbag2 recording holds them:
  /camera/front/image_raw/compressed  sensor_msgs/msg/CompressedImage
  /camera/front/camera_info           sensor_msgs/msg/CameraInfo
  /odom                               nav_msgs/msg/Odometry  (pose in map, twist in base_link)
  /tf_static                          tf2_msgs/msg/TFMessage
`protobuf`: Foxglove messages, protobuf-encoded with the compiled Foxglove schemas
(foxglove-schemas-protobuf) by mcap-protobuf-support's writer (profile ""), as the Foxglove SDK
records a camera as video and the ego as transforms:
  /camera/front/video        foxglove.CompressedVideo    (H.264 Annex B, one frame a message, no
                                                          B-frames, an IDR with SPS/PPS every 12)
  /camera/front/calibration  foxglove.CameraCalibration
  /tf                        foxglove.FrameTransforms    (odom -> base_link, 50 Hz)
  /tf_static                 foxglove.FrameTransforms    (base_link -> camera_front, once)
`ros1`: ROS 1 messages with their ros1msg definitions, written by mcap-ros1-support's writer
(profile "ros1"), as `mcap convert` leaves a rosbag: the ros2 flavour's topics with the ROS 1
types (headers with seq, CameraInfo's D/K/R/P).

Timing is that of a real recording: every message carries the sensor's capture time in its
header stamp and the recorder's receive time as MCAP log time (a few ms later for odometry,
~20 ms later for the camera). The camera is not synchronised with odometry (a 30 ms phase and
+-10 ms jitter), and odometry comes up 100 ms after the camera, so the first image has no pose.
The world is simulated at 100 Hz and every stamp falls on that grid, so each message shows the
world exactly at its stamp. Logs cycle through the flavours (index 0 json, 1 ros2, 2 protobuf,
3 ros1, 4 json, ...).
The bytes are a pure function of the arguments.
"""

from __future__ import annotations

import base64
import fractions
import json
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import av
import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from dawn_data import __version__
from dawn_data.geometry import matrix_to_quaternion_xyzw, yaw_to_quaternion_xyzw
from dawn_data.records import Camera
from dawn_data.staging import staged_folder
from dawn_data.synth import render
from dawn_data.synth.parallel import Progress, map_logs
from dawn_data.synth.world import SynthLog, simulate_log

FLAVOURS = ("json", "ros2", "protobuf", "ros1")
SIM_HZ = 100.0  # world sampling rate: the time grid every message stamp falls on
CAMERA_EVERY = 10  # sim steps between camera frames: 10 Hz
CAMERA_PHASE = 3  # sim steps the camera fires after a pose sample
CAMERA_JITTER = 1  # +- sim steps of trigger jitter
POSE_EVERY = 2  # sim steps between pose messages: 50 Hz
POSE_START = 10  # sim step of the first pose message (odometry starts after the camera)
IMAGE_SIZE = (640, 360)  # W x H
HFOV_DEG = 70.0
JPEG_QUALITY = 85
VIDEO_KEYFRAME_EVERY = 12  # camera frames between IDR pictures (1.2 s at 10 Hz)
VIDEO_CRF = 18
CHUNK_SIZE = 512 * 1024
MAP_FRAME, ODOM_FRAME, BASE_FRAME, CAMERA_FRAME = "map", "odom", "base_link", "camera_front"
TOPICS = {
    "json": {
        "image": "/camera/front/compressed",
        "calibration": "/camera/front/calibration",
        "pose": "/ego/pose",
        "tf_static": "/tf_static",
    },
    "ros2": {
        "image": "/camera/front/image_raw/compressed",
        "calibration": "/camera/front/camera_info",
        "pose": "/odom",
        "tf_static": "/tf_static",
    },
    "protobuf": {
        "image": "/camera/front/video",
        "calibration": "/camera/front/calibration",
        "pose": "/tf",
        "tf_static": "/tf_static",
    },
}
TOPICS["ros1"] = dict(TOPICS["ros2"])
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}

# ---------------------------------------------------------------------------------------------
# Foxglove JSON schemas (field names and types of the published foxglove schemas)


def _object(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": properties}


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _vector3(title: str, description: str) -> dict[str, Any]:
    return _object(title, description, {k: _number(f"{k} coordinate") for k in "xyz"})


def _quaternion(description: str) -> dict[str, Any]:
    props = {k: _number(f"{k} component") for k in "xyzw"}
    return _object("foxglove.Quaternion", description, props)


def _time(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
    }


def _numbers(description: str, count: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": description}
    if count is not None:
        out["minItems"] = out["maxItems"] = count
    return out


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": _object(
        "foxglove.CompressedImage",
        "An image compressed with a still-image codec",
        {
            "timestamp": _time("Capture time of the image"),
            "frame_id": {"type": "string", "description": "Optical frame of the camera"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image"},
            "format": {"type": "string", "description": "Codec: jpeg, png or webp"},
        },
    ),
    "foxglove.CameraCalibration": _object(
        "foxglove.CameraCalibration",
        "Pinhole camera model of one camera",
        {
            "timestamp": _time("Time the calibration applies from"),
            "frame_id": {"type": "string", "description": "Optical frame of the camera"},
            "width": {"type": "integer", "minimum": 0, "description": "Image width, px"},
            "height": {"type": "integer", "minimum": 0, "description": "Image height, px"},
            "distortion_model": {"type": "string", "description": "plumb_bob or rational_polynomial"},
            "D": _numbers("Distortion coefficients"),
            "K": _numbers("Row-major 3x3 intrinsic matrix", 9),
            "R": _numbers("Row-major 3x3 rectification matrix", 9),
            "P": _numbers("Row-major 3x4 projection matrix", 12),
        },
    ),
    "foxglove.PoseInFrame": _object(
        "foxglove.PoseInFrame",
        "A timestamped pose in a named frame",
        {
            "timestamp": _time("Time of the pose"),
            "frame_id": {"type": "string", "description": "Frame the pose is expressed in"},
            "pose": _object(
                "foxglove.Pose",
                "Position and orientation",
                {
                    "position": _vector3("foxglove.Vector3", "Position, m"),
                    "orientation": _quaternion("Orientation"),
                },
            ),
        },
    ),
    "foxglove.FrameTransform": _object(
        "foxglove.FrameTransform",
        "The pose of a child frame in its parent frame",
        {
            "timestamp": _time("Time of the transform"),
            "parent_frame_id": {"type": "string", "description": "Parent frame"},
            "child_frame_id": {"type": "string", "description": "Child frame"},
            "translation": _vector3("foxglove.Vector3", "Child origin in the parent frame, m"),
            "rotation": _quaternion("Child orientation in the parent frame"),
        },
    ),
}

# ---------------------------------------------------------------------------------------------
# ROS 2 message definitions, concatenated as rosbag2 stores them (dependencies after "MSG:")

_SEP = "=" * 80
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
_QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
_POSE = "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation"
_POSE_COV = "MSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance"
_TWIST = "MSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular"
_TWIST_COV = "MSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance"
_TRANSFORM = "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation"
_TRANSFORM_STAMPED = (
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\nTransform transform"
)
_ROI = (
    "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
    "bool do_rectify"
)


def _definition(main: str, *deps: str) -> str:
    return f"\n{_SEP}\n".join((main, *deps)) + "\n"


ROS2_DEFINITIONS: dict[str, str] = {
    "sensor_msgs/msg/CompressedImage": _definition(
        "std_msgs/Header header\nstring format\nuint8[] data", _HEADER, _TIME
    ),
    "sensor_msgs/msg/CameraInfo": _definition(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9]  k\nfloat64[9]  r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "RegionOfInterest roi",
        _HEADER,
        _TIME,
        _ROI,
    ),
    "nav_msgs/msg/Odometry": _definition(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist",
        _HEADER,
        _TIME,
        _POSE_COV,
        _POSE,
        _POINT,
        _QUATERNION,
        _TWIST_COV,
        _TWIST,
        _VECTOR3,
    ),
    "geometry_msgs/msg/PoseStamped": _definition(
        "std_msgs/Header header\nPose pose", _HEADER, _TIME, _POSE, _POINT, _QUATERNION
    ),
    "geometry_msgs/msg/PoseWithCovarianceStamped": _definition(
        "std_msgs/Header header\nPoseWithCovariance pose",
        _HEADER,
        _TIME,
        _POSE_COV,
        _POSE,
        _POINT,
        _QUATERNION,
    ),
    "tf2_msgs/msg/TFMessage": _definition(
        "geometry_msgs/TransformStamped[] transforms",
        _TRANSFORM_STAMPED,
        _HEADER,
        _TIME,
        _TRANSFORM,
        _VECTOR3,
        _QUATERNION,
    ),
}

# ROS 1 message definitions as rosbag stores them (`gendeps --cat`): no builtin_interfaces (time is
# a primitive), headers with seq, no default values. Their MD5 sums are those of the ROS 1 packages.

_HEADER_ROS1 = "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id"
_QUATERNION_ROS1 = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w"

ROS1_DEFINITIONS: dict[str, str] = {
    "sensor_msgs/CompressedImage": _definition("Header header\nstring format\nuint8[] data", _HEADER_ROS1),
    "sensor_msgs/CameraInfo": _definition(
        "Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] D\n"
        "float64[9]  K\nfloat64[9]  R\nfloat64[12] P\nuint32 binning_x\nuint32 binning_y\n"
        "RegionOfInterest roi",
        _HEADER_ROS1,
        _ROI,
    ),
    "nav_msgs/Odometry": _definition(
        "Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist",
        _HEADER_ROS1,
        _POSE_COV,
        _POSE,
        _POINT,
        _QUATERNION_ROS1,
        _TWIST_COV,
        _TWIST,
        _VECTOR3,
    ),
    "geometry_msgs/PoseStamped": _definition(
        "Header header\nPose pose", _HEADER_ROS1, _POSE, _POINT, _QUATERNION_ROS1
    ),
    "tf2_msgs/TFMessage": _definition(
        "geometry_msgs/TransformStamped[] transforms",
        _TRANSFORM_STAMPED,
        _HEADER_ROS1,
        _TRANSFORM,
        _VECTOR3,
        _QUATERNION_ROS1,
    ),
}

# ---------------------------------------------------------------------------------------------
# Message builders: plain dicts, JSON-dumped for the json flavour, CDR-encoded for ros2; the
# protobuf and ros1 writers take them converted to their message objects (see the sinks)


def _xyz(v) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _xyzw(q) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def foxglove_time(stamp_ns: int) -> dict[str, int]:
    return {"sec": int(stamp_ns // 1_000_000_000), "nsec": int(stamp_ns % 1_000_000_000)}


def ros_header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    return {
        "stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
        "frame_id": frame_id,
    }


def json_compressed_image(stamp_ns: int, frame_id: str, data: bytes, fmt: str = "jpeg") -> dict[str, Any]:
    return {
        "timestamp": foxglove_time(stamp_ns),
        "frame_id": frame_id,
        "data": base64.b64encode(data).decode("ascii"),
        "format": fmt,
    }


def json_pose_in_frame(stamp_ns: int, frame_id: str, position, orientation) -> dict[str, Any]:
    return {
        "timestamp": foxglove_time(stamp_ns),
        "frame_id": frame_id,
        "pose": {"position": _xyz(position), "orientation": _xyzw(orientation)},
    }


def json_frame_transform(stamp_ns: int, parent: str, child: str, translation, rotation) -> dict[str, Any]:
    return {
        "timestamp": foxglove_time(stamp_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _xyz(translation),
        "rotation": _xyzw(rotation),
    }


def _projection(k: np.ndarray) -> list[float]:
    return [float(v) for v in np.hstack([k, np.zeros((3, 1))]).reshape(-1)]


def json_camera_calibration(stamp_ns: int, frame_id: str, cam: Camera) -> dict[str, Any]:
    k = np.asarray(cam.intrinsics, dtype=np.float64)
    return {
        "timestamp": foxglove_time(stamp_ns),
        "frame_id": frame_id,
        "width": int(cam.width),
        "height": int(cam.height),
        "distortion_model": "plumb_bob",
        "D": [0.0] * 5,
        "K": [float(v) for v in k.reshape(-1)],
        "R": [float(v) for v in np.eye(3).reshape(-1)],
        "P": _projection(k),
    }


def ros_compressed_image(stamp_ns: int, frame_id: str, data: bytes, fmt: str) -> dict[str, Any]:
    return {"header": ros_header(stamp_ns, frame_id), "format": fmt, "data": bytes(data)}


def ros_camera_info(stamp_ns: int, frame_id: str, cam: Camera) -> dict[str, Any]:
    k = np.asarray(cam.intrinsics, dtype=np.float64)
    return {
        "header": ros_header(stamp_ns, frame_id),
        "height": int(cam.height),
        "width": int(cam.width),
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [float(v) for v in k.reshape(-1)],
        "r": [float(v) for v in np.eye(3).reshape(-1)],
        "p": _projection(k),
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _covariance(diagonal: tuple[float, ...]) -> list[float]:
    return [float(v) for v in np.diag(diagonal).reshape(-1)]


def ros_odometry(
    stamp_ns: int, frame_id: str, child: str, position, orientation, linear, angular
) -> dict[str, Any]:
    return {
        "header": ros_header(stamp_ns, frame_id),
        "child_frame_id": child,
        "pose": {
            "pose": {"position": _xyz(position), "orientation": _xyzw(orientation)},
            "covariance": _covariance((0.01, 0.01, 0.04, 1e-4, 1e-4, 4e-4)),
        },
        "twist": {
            "twist": {"linear": _xyz(linear), "angular": _xyz(angular)},
            "covariance": _covariance((0.0025, 0.0025, 0.01, 1e-4, 1e-4, 1e-4)),
        },
    }


def ros_pose_stamped(stamp_ns: int, frame_id: str, position, orientation) -> dict[str, Any]:
    return {
        "header": ros_header(stamp_ns, frame_id),
        "pose": {"position": _xyz(position), "orientation": _xyzw(orientation)},
    }


def ros_tf_message(transforms: list[tuple[int, str, str, Any, Any]]) -> dict[str, Any]:
    """TFMessage from (stamp_ns, parent, child, translation, rotation xyzw) tuples."""
    return {
        "transforms": [
            {
                "header": ros_header(stamp, parent),
                "child_frame_id": child,
                "transform": {"translation": _xyz(t), "rotation": _xyzw(q)},
            }
            for stamp, parent, child, t, q in transforms
        ]
    }


def json_frame_transforms(transforms: list[tuple[int, str, str, Any, Any]]) -> dict[str, Any]:
    """foxglove.FrameTransforms from (stamp_ns, parent, child, translation, rotation xyzw) tuples."""
    return {"transforms": [json_frame_transform(*t) for t in transforms]}


def foxglove_compressed_video(stamp_ns: int, frame_id: str, data: bytes, fmt: str = "h264") -> dict[str, Any]:
    """foxglove.CompressedVideo, data as bytes (protobuf has a bytes field; JSON would base64 it)."""
    return {"timestamp": foxglove_time(stamp_ns), "frame_id": frame_id, "data": bytes(data), "format": fmt}


def ros1_fields(message: dict[str, Any], seq: int = 0) -> dict[str, Any]:
    """A ROS 2 message dict (as the ros_* builders give) in its ROS 1 spelling: headers carry `seq`,
    stamps are secs/nsecs, CameraInfo's matrices are upper-case (D, K, R, P)."""

    def convert(value: Any) -> Any:
        if isinstance(value, list):
            return [convert(v) for v in value]
        if not isinstance(value, dict):
            return value
        out = {}
        if "stamp" in value and "frame_id" in value:
            out["seq"] = seq
        for key, v in value.items():
            if key == "stamp":
                out[key] = {"secs": v["sec"], "nsecs": v["nanosec"]}
            else:
                out[key.upper() if key in ("d", "k", "r", "p") else key] = convert(v)
        return out

    return convert(message)


# ---------------------------------------------------------------------------------------------
# Message objects of the official protobuf and ROS 1 writers


def protobuf_message(type_name: str, fields: dict[str, Any]):
    """A Foxglove message dict (as the json_* / foxglove_* builders give) as the compiled Foxglove
    protobuf class (foxglove-schemas-protobuf): timestamps become google.protobuf.Timestamp,
    base64 strings bytes."""
    import importlib

    name = type_name.removeprefix("foxglove.")
    cls = getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)
    message = cls()
    _fill_protobuf(message, fields)
    return message


def _fill_protobuf(message, fields: dict[str, Any]) -> None:
    for key, value in fields.items():
        field = message.DESCRIPTOR.fields_by_name[key]
        if field.message_type is None:
            if isinstance(value, list):
                getattr(message, key).extend(value)
            elif field.type == field.TYPE_BYTES and isinstance(value, str):
                setattr(message, key, base64.b64decode(value))
            else:
                setattr(message, key, value)
        elif isinstance(value, list):
            for item in value:
                _fill_protobuf(getattr(message, key).add(), item)
        elif field.message_type.full_name == "google.protobuf.Timestamp":
            getattr(message, key).FromNanoseconds(value["sec"] * 1_000_000_000 + value["nsec"])
        else:
            getattr(message, key).SetInParent()  # present even where every value is the default
            _fill_protobuf(getattr(message, key), value)


@cache
def _ros1_classes(type_name: str) -> dict[str, type]:
    """genpy classes of a ROS 1 type and its dependencies, generated from its definition as
    mcap-ros1-support's decoder generates them (the same genpy, ROS's own where installed)."""
    try:
        from genpy import dynamic  # a ROS 1 environment's genpy
    except ImportError:
        from mcap_ros1._vendor.genpy import dynamic

    return dynamic.generate_dynamic(type_name, ROS1_DEFINITIONS[type_name])


def ros1_message(type_name: str, fields: dict[str, Any]):
    """A ROS 1 message dict (see ros1_fields) as the genpy message mcap-ros1-support's writer takes."""
    try:
        from genpy import Time
    except ImportError:
        from mcap_ros1._vendor.genpy import Time

    classes = _ros1_classes(type_name)

    def build(name: str, value: dict[str, Any]):
        cls = classes[name]
        kwargs = {}
        for slot, slot_type in zip(cls.__slots__, cls._slot_types):
            base, is_array = slot_type.split("[")[0], "[" in slot_type
            v = value[slot]
            if base == "time":
                kwargs[slot] = Time(v["secs"], v["nsecs"])
            elif base in classes:
                kwargs[slot] = [build(base, x) for x in v] if is_array else build(base, v)
            else:
                kwargs[slot] = v
        return cls(**kwargs)

    return build(type_name, fields)


class H264Stream:
    """libx264 through PyAV, one Annex B access unit per frame as a live encoder sends it: no
    B-frames or look-ahead (each frame is out before the next is captured), an IDR with its SPS and
    PPS every VIDEO_KEYFRAME_EVERY frames. Deterministic: one thread, no scene-cut keyframes."""

    def __init__(self, width: int, height: int, fps: float) -> None:
        self._ctx = av.CodecContext.create("libx264", "w")
        self._ctx.width, self._ctx.height, self._ctx.pix_fmt = width, height, "yuv420p"
        self._ctx.time_base = fractions.Fraction(1, 1000)
        self._ctx.framerate = fractions.Fraction(fps).limit_denominator(1000)
        self._ctx.gop_size = VIDEO_KEYFRAME_EVERY
        self._ctx.max_b_frames = 0
        self._ctx.options = {
            "preset": "veryfast",
            "tune": "zerolatency",
            "crf": str(VIDEO_CRF),
            "threads": "1",
            "x264-params": f"keyint={VIDEO_KEYFRAME_EVERY}:min-keyint={VIDEO_KEYFRAME_EVERY}:"
            "scenecut=0:repeat-headers=1:bframes=0",
        }
        self._pts = 0

    def encode(self, rgb: np.ndarray) -> bytes:
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self._pts
        self._pts += 100
        packets = self._ctx.encode(frame)
        if len(packets) != 1:
            raise RuntimeError(f"H.264 encoder gave {len(packets)} packets for one frame")
        return bytes(packets[0])

    def close(self) -> None:
        if self._ctx.encode(None):
            raise RuntimeError("H.264 encoder held frames back")


# ---------------------------------------------------------------------------------------------
# Recording


def _camera_steps(n: int, rng: np.random.Generator) -> np.ndarray:
    """Sim steps of the camera's frames: a fixed rate with trigger jitter, strictly increasing."""
    base = np.arange(CAMERA_PHASE, n - CAMERA_JITTER, CAMERA_EVERY)
    return base + rng.integers(-CAMERA_JITTER, CAMERA_JITTER + 1, len(base))


def _messages(log: SynthLog, cam: Camera, rng: np.random.Generator) -> list[tuple]:
    """(log_time_ns, stream order, topic, kind, payload) of every message, in recording order."""
    t_ns = log.t_us.astype(np.int64) * 1000
    out: list[tuple] = []
    s2e = np.asarray(cam.sensor2ego, dtype=np.float64)
    mount = (s2e[:3, 3], matrix_to_quaternion_xyzw(s2e[:3, :3]))
    out.append((int(t_ns[0]), 0, "tf_static", int(t_ns[0]), mount))
    for i in range(POSE_START, log.n, POSE_EVERY):
        latency = int(rng.integers(1_000_000, 3_000_000))
        out.append((int(t_ns[i]) + latency, 1, "pose", int(t_ns[i]), i))
    for i in _camera_steps(log.n, rng):
        latency = int(rng.integers(18_000_000, 24_000_000))
        stamp = int(t_ns[i])
        out.append((stamp + latency, 2, "image", stamp, int(i)))
        out.append((stamp + latency, 3, "calibration", stamp, None))
    out.sort(key=lambda m: (m[0], m[1]))
    return out


def _payload(
    log: SynthLog, flavour: str, cam: Camera, kind: str, stamp: int, arg, video: H264Stream | None = None
) -> dict[str, Any]:
    """The message of `kind` as a dict: Foxglove fields for json and protobuf, ROS 2 ones for ros2
    and ros1 (the sinks turn them into each writer's message objects)."""
    foxglove = flavour in ("json", "protobuf")
    if kind == "tf_static":
        t, q = arg
        if flavour == "json":
            return json_frame_transform(stamp, BASE_FRAME, CAMERA_FRAME, t, q)
        if flavour == "protobuf":
            return json_frame_transforms([(stamp, BASE_FRAME, CAMERA_FRAME, t, q)])
        return ros_tf_message([(stamp, BASE_FRAME, CAMERA_FRAME, t, q)])
    if kind == "calibration":
        f = json_camera_calibration if foxglove else ros_camera_info
        return f(stamp, CAMERA_FRAME, cam)
    if kind == "image":
        rgb = render.render(log, arg, cam)
        if flavour == "protobuf":
            return foxglove_compressed_video(stamp, CAMERA_FRAME, video.encode(rgb))
        data = render.jpeg(rgb, JPEG_QUALITY)
        if flavour == "json":
            return json_compressed_image(stamp, CAMERA_FRAME, data, "jpeg")
        # the format string compressed_image_transport writes for a JPEG of a colour image
        return ros_compressed_image(stamp, CAMERA_FRAME, data, "rgb8; jpeg compressed bgr8")
    x, y, z, yaw, vx, vy, _, _, yaw_rate = (float(v) for v in log.ego[arg])
    q = yaw_to_quaternion_xyzw(yaw)
    if flavour == "json":
        return json_pose_in_frame(stamp, MAP_FRAME, (x, y, z), q)
    if flavour == "protobuf":  # the odometry frame is the world frame of this simulation
        return json_frame_transforms([(stamp, ODOM_FRAME, BASE_FRAME, (x, y, z), q)])
    return ros_odometry(stamp, MAP_FRAME, BASE_FRAME, (x, y, z), q, (vx, vy, 0.0), (0.0, 0.0, yaw_rate))


_JSON_TYPES = {
    "image": "foxglove.CompressedImage",
    "calibration": "foxglove.CameraCalibration",
    "pose": "foxglove.PoseInFrame",
    "tf_static": "foxglove.FrameTransform",
}
_ROS2_TYPES = {
    "image": "sensor_msgs/msg/CompressedImage",
    "calibration": "sensor_msgs/msg/CameraInfo",
    "pose": "nav_msgs/msg/Odometry",
    "tf_static": "tf2_msgs/msg/TFMessage",
}
_PROTOBUF_TYPES = {
    "image": "foxglove.CompressedVideo",
    "calibration": "foxglove.CameraCalibration",
    "pose": "foxglove.FrameTransforms",
    "tf_static": "foxglove.FrameTransforms",
}
_ROS1_TYPES = {kind: name.replace("/msg/", "/") for kind, name in _ROS2_TYPES.items()}
TYPES = {"json": _JSON_TYPES, "ros2": _ROS2_TYPES, "protobuf": _PROTOBUF_TYPES, "ros1": _ROS1_TYPES}

Sink = tuple[Callable[..., None], Callable[[], None]]


def _json_sink(f, compression: CompressionType) -> Sink:
    writer = McapWriter(f, chunk_size=CHUNK_SIZE, compression=compression)
    writer.start(profile="", library=f"dawn-data {__version__}")
    channels = {}
    for kind, name in _JSON_TYPES.items():
        schema = json.dumps(JSON_SCHEMAS[name], sort_keys=True).encode()
        sid = writer.register_schema(name, "jsonschema", schema)
        channels[kind] = writer.register_channel(TOPICS["json"][kind], "json", sid)

    def write(kind: str, payload: dict, log_time: int, publish_time: int, sequence: int) -> None:
        data = json.dumps(payload, separators=(",", ":")).encode()
        writer.add_message(channels[kind], log_time, data, publish_time, sequence)

    return write, writer.finish


def _ros2_sink(f, compression: CompressionType) -> Sink:
    writer = Ros2Writer(f, chunk_size=CHUNK_SIZE, compression=compression)
    schemas = {
        kind: writer.register_msgdef(name, ROS2_DEFINITIONS[name]) for kind, name in _ROS2_TYPES.items()
    }

    def write(kind: str, payload: dict, log_time: int, publish_time: int, sequence: int) -> None:
        writer.write_message(TOPICS["ros2"][kind], schemas[kind], payload, log_time, publish_time, sequence)

    return write, writer.finish


def _protobuf_sink(f, compression: CompressionType) -> Sink:
    from mcap_protobuf.writer import Writer as ProtobufWriter

    writer = ProtobufWriter(f, chunk_size=CHUNK_SIZE, compression=compression)

    def write(kind: str, payload: dict, log_time: int, publish_time: int, sequence: int) -> None:
        message = protobuf_message(_PROTOBUF_TYPES[kind], payload)
        writer.write_message(TOPICS["protobuf"][kind], message, log_time, publish_time, sequence)

    return write, writer.finish


def _ros1_sink(f, compression: CompressionType) -> Sink:
    from mcap_ros1.writer import Writer as Ros1Writer

    writer = Ros1Writer(f, chunk_size=CHUNK_SIZE, compression=compression)

    def write(kind: str, payload: dict, log_time: int, publish_time: int, sequence: int) -> None:
        message = ros1_message(_ROS1_TYPES[kind], ros1_fields(payload, sequence))
        writer.write_message(TOPICS["ros1"][kind], message, log_time, publish_time, sequence)

    return write, writer.finish


_SINKS = {"json": _json_sink, "ros2": _ros2_sink, "protobuf": _protobuf_sink, "ros1": _ros1_sink}


def write_recording(
    path: Path,
    log: SynthLog,
    flavour: str,
    image_size: tuple[int, int] = IMAGE_SIZE,
    compression: str = "zstd",
) -> None:
    """One simulated log (sampled at SIM_HZ) as an MCAP file at `path`."""
    if flavour not in FLAVOURS:
        raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
    if compression not in COMPRESSION:
        raise ValueError(f"compression must be one of {sorted(COMPRESSION)}, got {compression!r}")
    cam = render.front_camera(*image_size, hfov_deg=HFOV_DEG)
    rng = np.random.default_rng([0x3CA9, log.seed, log.index])
    sequence: dict[str, int] = {}
    video = H264Stream(*image_size, fps=SIM_HZ / CAMERA_EVERY) if flavour == "protobuf" else None
    with open(path, "wb") as f:
        write, finish = _SINKS[flavour](f, COMPRESSION[compression])
        for log_time, _, kind, stamp, arg in _messages(log, cam, rng):
            seq = sequence.get(kind, 0)
            sequence[kind] = seq + 1
            # publish time: when the driver sent it, between capture and receipt
            publish = stamp + (log_time - stamp) // 2
            write(kind, _payload(log, flavour, cam, kind, stamp, arg, video), log_time, publish, seq)
        if video is not None:
            video.close()
        finish()


def write(
    out: Path,
    logs: int = 4,
    seconds: float = 20.0,
    seed: int = 0,
    *,
    scenarios: str = "",
    flavour: str | None = None,
    image_size: tuple[int, int] = IMAGE_SIZE,
    compression: str = "zstd",
    workers: int = 1,
    progress: Progress | None = None,
) -> None:
    """Write `logs` simulated logs of `seconds` each as `out/<log>.mcap`, `workers` at once (the same
    files whatever the number; `progress(done, total)` is called as logs finish).

    `flavour` None cycles through FLAVOURS by log index (json, ros2, protobuf, ros1); one of them
    writes all logs in that flavour. The corpus is built in a temporary sibling folder and renamed into
    place, replacing any previous `out`, so a failure leaves nothing half-written behind.
    `scenarios`: the world's scenario families, e.g. 'light,pedestrian' or 'all' (none by default;
    dawn_data.synth.scenarios).
    """
    if flavour is not None and flavour not in FLAVOURS:
        raise ValueError(f"flavour must be one of {FLAVOURS} or None, got {flavour!r}")
    out = Path(out)
    with staged_folder(out) as tmp:
        kinds = [flavour or FLAVOURS[i % len(FLAVOURS)] for i in range(logs)]
        jobs = [(tmp, seed, i, seconds, scenarios, kinds[i], image_size, compression) for i in range(logs)]
        map_logs(_write_log, jobs, workers, progress)


def _write_log(
    root: Path,
    seed: int,
    index: int,
    seconds: float,
    scenarios: str,
    kind: str,
    image_size: tuple[int, int],
    compression: str,
) -> None:
    log = simulate_log(seed, index, seconds, hz=SIM_HZ, scenarios=scenarios)
    write_recording(root / f"{log.name}.mcap", log, kind, image_size, compression)
