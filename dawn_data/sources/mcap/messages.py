"""MCAP messages this reader decodes, normalised across encodings (Foxglove JSON, ROS 2 CDR)."""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from dawn_data.errors import DawnDataError

# schema name ("pkg/msg/Type" and "pkg/Type" alike) -> what the message holds
SCHEMA_KINDS: dict[str, str] = {
    "foxglove.CompressedImage": "image",
    "sensor_msgs/CompressedImage": "image",
    "foxglove.PoseInFrame": "pose_in_frame",
    "geometry_msgs/PoseStamped": "pose_stamped",
    "geometry_msgs/PoseWithCovarianceStamped": "pose_cov_stamped",
    "nav_msgs/Odometry": "odometry",
    "foxglove.FrameTransform": "transform",
    "foxglove.FrameTransforms": "transforms",
    "tf2_msgs/TFMessage": "tf",
    "foxglove.CameraCalibration": "calibration",
    "sensor_msgs/CameraInfo": "camera_info",
}
POSE_KINDS = ("pose_in_frame", "pose_stamped", "pose_cov_stamped", "odometry", "transform")
STATIC_KINDS = ("transform", "transforms", "tf")
CALIBRATION_KINDS = ("calibration", "camera_info")
# (message encoding, schema encoding) pairs this reader decodes
ENCODINGS = {("json", "jsonschema"), ("json", ""), ("cdr", "ros2msg")}
IMAGE_FORMATS = ("jpeg", "jpg", "png", "webp")
MAX_SEC = 2**32 - 1  # stamps are 32-bit seconds in both Foxglove and ROS 2
MAX_PIXELS = 2**31 - 1


def schema_kind(name: str) -> str | None:
    """What a schema name describes (image, odometry, ...), or None for schemas this reader ignores."""
    return SCHEMA_KINDS.get(name.replace("/msg/", "/"))


@dataclass(frozen=True)
class ImageMessage:
    stamp_ns: int
    frame_id: str
    format: str
    data: bytes


@dataclass(frozen=True)
class PoseMessage:
    stamp_ns: int
    frame_id: str  # the frame the pose is in (map / odom)
    child_frame_id: str | None  # the frame whose pose it is, where the message says
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w
    linear: tuple[float, float, float] | None = None  # twist in the child frame, m/s
    angular: tuple[float, float, float] | None = None  # rad/s


@dataclass(frozen=True)
class CalibrationMessage:
    stamp_ns: int
    frame_id: str
    width: int
    height: int
    k: tuple[float, ...]  # 9, row-major


@dataclass(frozen=True)
class TransformMessage:
    stamp_ns: int
    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w

    def as_pose(self) -> PoseMessage:
        return PoseMessage(self.stamp_ns, self.parent, self.child, self.translation, self.rotation)


class _Bad(Exception):
    """A malformed field; the channel decoder turns it into a DawnDataError naming file and topic."""


def _field(obj: Any, name: str) -> Any:
    # JSON objects are dicts; decoded ROS 2 messages are SimpleNamespace subclasses
    if isinstance(obj, dict):
        if name not in obj:
            raise _Bad(f"missing field {name!r}")
        return obj[name]
    if isinstance(obj, SimpleNamespace):
        if not hasattr(obj, name):
            raise _Bad(f"missing field {name!r}")
        return getattr(obj, name)
    raise _Bad(f"expected an object holding {name!r}, got {type(obj).__name__}")


def _real(obj: Any, name: str) -> float:
    v = _field(obj, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _Bad(f"field {name!r} must be a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v):
        raise _Bad(f"field {name!r} is not finite")
    return v


def _int(obj: Any, name: str, lo: int = 0, hi: int | None = None) -> int:
    v = _field(obj, name)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _Bad(f"field {name!r} must be an integer, got {type(v).__name__}")
    if v < lo or (hi is not None and v > hi):
        raise _Bad(f"field {name!r} = {v} is out of range")
    return int(v)


def _str(obj: Any, name: str) -> str:
    v = _field(obj, name)
    if not isinstance(v, str):
        raise _Bad(f"field {name!r} must be a string, got {type(v).__name__}")
    return v


def _vec3(obj: Any) -> tuple[float, float, float]:
    return _real(obj, "x"), _real(obj, "y"), _real(obj, "z")


def _quat(obj: Any) -> tuple[float, float, float, float]:
    q = (_real(obj, "x"), _real(obj, "y"), _real(obj, "z"), _real(obj, "w"))
    n = math.sqrt(sum(v * v for v in q))
    if not n > 1e-9 or not math.isfinite(n):
        raise _Bad("orientation quaternion has zero length")
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def _foxglove_time(obj: Any) -> int:
    t = _field(obj, "timestamp")
    return _int(t, "sec", 0, MAX_SEC) * 1_000_000_000 + _int(t, "nsec", 0, 999_999_999)


def _ros_time(obj: Any) -> int:
    header = _field(obj, "header")
    t = _field(header, "stamp")
    return _int(t, "sec", 0, MAX_SEC) * 1_000_000_000 + _int(t, "nanosec", 0, 999_999_999)


def _ros_frame(obj: Any) -> str:
    return _str(_field(obj, "header"), "frame_id")


def _numbers(obj: Any, name: str, count: int) -> tuple[float, ...]:
    v = _field(obj, name)
    if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__len__") or len(v) != count:
        raise _Bad(f"field {name!r} must be a list of {count} numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
            raise _Bad(f"field {name!r} must hold finite numbers")
        out.append(float(x))
    return tuple(out)


def _image_bytes(obj: Any, encoding: str) -> bytes:
    data = _field(obj, "data")
    if encoding == "json":
        if not isinstance(data, str):
            raise _Bad("field 'data' must be a base64 string")
        try:
            return base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError) as e:
            raise _Bad(f"field 'data' is not valid base64 ({e})") from None
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _Bad("field 'data' must be bytes")
    return bytes(data)


def _parse(kind: str, encoding: str, obj: Any):
    """One decoded message (a JSON object or a ROS 2 message) -> the normalised record(s)."""
    if kind == "image":
        stamp = _foxglove_time(obj) if encoding == "json" else _ros_time(obj)
        frame = _str(obj, "frame_id") if encoding == "json" else _ros_frame(obj)
        return ImageMessage(stamp, frame, _str(obj, "format"), _image_bytes(obj, encoding))
    if kind == "pose_in_frame":
        pose = _field(obj, "pose")
        return PoseMessage(
            _foxglove_time(obj),
            _str(obj, "frame_id"),
            None,
            _vec3(_field(pose, "position")),
            _quat(_field(pose, "orientation")),
        )
    if kind in ("pose_stamped", "pose_cov_stamped", "odometry"):
        pose = _field(obj, "pose")
        if kind != "pose_stamped":
            pose = _field(pose, "pose")
        linear = angular = None
        child = None
        if kind == "odometry":
            child = _str(obj, "child_frame_id")
            twist = _field(_field(obj, "twist"), "twist")
            linear, angular = _vec3(_field(twist, "linear")), _vec3(_field(twist, "angular"))
        return PoseMessage(
            _ros_time(obj),
            _ros_frame(obj),
            child,
            _vec3(_field(pose, "position")),
            _quat(_field(pose, "orientation")),
            linear,
            angular,
        )
    if kind == "transform":
        return TransformMessage(
            _foxglove_time(obj),
            _str(obj, "parent_frame_id"),
            _str(obj, "child_frame_id"),
            _vec3(_field(obj, "translation")),
            _quat(_field(obj, "rotation")),
        )
    if kind in ("transforms", "tf"):
        items = _field(obj, "transforms")
        if not isinstance(items, list):
            raise _Bad("field 'transforms' must be a list")
        if kind == "transforms":
            return [_parse("transform", encoding, t) for t in items]
        return [
            TransformMessage(
                _ros_time(t),
                _ros_frame(t),
                _str(t, "child_frame_id"),
                _vec3(_field(_field(t, "transform"), "translation")),
                _quat(_field(_field(t, "transform"), "rotation")),
            )
            for t in items
        ]
    if kind in ("calibration", "camera_info"):
        json_msg = kind == "calibration"
        return CalibrationMessage(
            _foxglove_time(obj) if json_msg else _ros_time(obj),
            _str(obj, "frame_id") if json_msg else _ros_frame(obj),
            _int(obj, "width", 0, MAX_PIXELS),
            _int(obj, "height", 0, MAX_PIXELS),
            _numbers(obj, "K" if json_msg else "k", 9),
        )
    raise _Bad(f"no parser for {kind}")


class ChannelDecoder:
    """Decodes the messages of one channel into normalised records; refuses what it cannot read.

    Construction raises DawnDataError for an encoding or schema this reader does not handle;
    calling it raises DawnDataError (naming the file, topic and log time) for a malformed message.
    """

    def __init__(self, path: Path, channel: Channel, schema: Schema | None) -> None:
        self.path, self.topic = path, channel.topic
        encoding = channel.message_encoding
        schema_encoding = schema.encoding if schema is not None else ""
        if (encoding, schema_encoding) not in ENCODINGS:
            raise DawnDataError(
                path,
                f"topic {channel.topic}: unsupported message encoding {encoding!r} with schema encoding "
                f"{schema_encoding!r} (this reader decodes json with jsonschema and cdr with ros2msg)",
            )
        if schema is None or schema_kind(schema.name) is None:
            name = "no schema" if schema is None else f"schema {schema.name!r}"
            raise DawnDataError(
                path, f"topic {channel.topic}: {name} is not a message type this reader knows"
            )
        self.encoding = encoding
        self.kind = schema_kind(schema.name)
        self.schema_name = schema.name
        self._cdr: Callable[[bytes], Any] | None = None
        if encoding == "cdr":
            try:
                self._cdr = Ros2DecoderFactory().decoder_for(encoding, schema)
            except Exception as e:  # noqa: BLE001 - any failure to parse the definition is the file's fault
                raise DawnDataError(
                    path, f"topic {channel.topic}: message definition does not parse ({e})"
                ) from None

    def __call__(self, data: bytes, log_time: int = 0):
        try:
            if self._cdr is not None:
                try:
                    obj = self._cdr(data)
                except Exception as e:  # noqa: BLE001 - the CDR decoder raises many types on bad bytes
                    raise _Bad(
                        f"CDR payload does not decode as {self.schema_name} ({type(e).__name__}: {e})"
                    ) from None
            else:
                try:
                    obj = json.loads(data)
                except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
                    raise _Bad(f"payload is not JSON ({e})") from None
                if not isinstance(obj, dict):
                    raise _Bad("JSON payload is not an object")
            return _parse(self.kind, self.encoding, obj)
        except _Bad as e:
            raise DawnDataError(
                self.path, f"topic {self.topic}: message at log time {log_time}: {e}"
            ) from None


def decode_image(img: ImageMessage, path: Path, topic: str, log_time: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB of one compressed image message."""
    fmt = img.format.lower()
    if not any(f in fmt for f in IMAGE_FORMATS):
        raise DawnDataError(
            path, f"topic {topic}: image at log time {log_time} has unsupported format {img.format!r}"
        )
    data = img.data
    # libjpeg decodes a truncated JPEG with only a warning: require the end-of-image marker
    if ("jpeg" in fmt or "jpg" in fmt) and (
        not data.startswith(b"\xff\xd8") or not data.rstrip(b"\x00").endswith(b"\xff\xd9")
    ):
        raise DawnDataError(path, f"topic {topic}: image at log time {log_time} is not a complete JPEG")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    except cv2.error:
        bgr = None
    if bgr is None:
        raise DawnDataError(
            path, f"topic {topic}: image at log time {log_time} does not decode as {img.format}"
        )
    return np.ascontiguousarray(bgr[..., ::-1])
