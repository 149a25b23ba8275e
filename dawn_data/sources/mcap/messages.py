"""MCAP messages this reader decodes, normalised across encodings.

Encodings: Foxglove JSON (jsonschema), Foxglove protobuf (a FileDescriptorSet per schema, decoded by
mcap-protobuf-support), ROS 2 CDR (ros2msg, mcap-ros2-support) and ROS 1 (ros1msg,
mcap-ros1-support). A message's layout follows its schema's family: `foxglove.*` messages carry
`timestamp` and `frame_id` at the top, ROS messages a `header`; the stamp's field names follow the
encoding (JSON sec/nsec, protobuf seconds/nanos, ROS 2 sec/nanosec, ROS 1 secs/nsecs).
"""

from __future__ import annotations

import base64
import binascii
import functools
import importlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Schema

from dawn_data.errors import DawnDataError
from dawn_data.sources.mcap import cdr_poses

# schema name ("pkg/msg/Type" and "pkg/Type" alike) -> what the message holds
SCHEMA_KINDS: dict[str, str] = {
    "foxglove.CompressedImage": "image",
    "foxglove.CompressedVideo": "video",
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
CAMERA_KINDS = ("image", "video")
# in order of preference for the default pose topic
POSE_KINDS = (
    "pose_in_frame",
    "pose_stamped",
    "pose_cov_stamped",
    "odometry",
    "transform",
    "transforms",
    "tf",
)
STATIC_KINDS = ("transform", "transforms", "tf")
CALIBRATION_KINDS = ("calibration", "camera_info")
# (message encoding, schema encoding) pairs this reader decodes
ENCODINGS = {
    ("json", "jsonschema"),
    ("json", ""),
    ("protobuf", "protobuf"),
    ("cdr", "ros2msg"),
    ("ros1", "ros1msg"),
}
# the decoder package of each binary encoding: (module, what the user installs)
BINARY_DECODERS = {
    "protobuf": ("mcap_protobuf.decoder", "mcap-protobuf-support"),
    "cdr": ("mcap_ros2.decoder", "mcap-ros2-support"),
    "ros1": ("mcap_ros1.decoder", "mcap-ros1-support"),
}
# stamp field names (seconds, nanoseconds) per message encoding
TIME_FIELDS = {
    "json": ("sec", "nsec"),
    "protobuf": ("seconds", "nanos"),
    "cdr": ("sec", "nanosec"),
    "ros1": ("secs", "nsecs"),
}
IMAGE_FORMATS = ("jpeg", "jpg", "png", "webp")
MAX_SEC = 2**32 - 1  # stamps are 32-bit seconds in Foxglove and ROS (uint32 in ROS 1, int32 in ROS 2)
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


_LEAVES = (str, bytes, bytearray, int, float, bool, list, tuple, type(None))


def _field(obj: Any, name: str) -> Any:
    # JSON objects are dicts; decoded protobuf, ROS 1 and ROS 2 messages are objects with attributes
    if isinstance(obj, dict):
        if name not in obj:
            raise _Bad(f"missing field {name!r}")
        return obj[name]
    if isinstance(obj, _LEAVES):
        raise _Bad(f"expected an object holding {name!r}, got {type(obj).__name__}")
    if hasattr(obj, "DESCRIPTOR") and hasattr(obj, "HasField"):  # a protobuf message
        if name not in obj.DESCRIPTOR.fields_by_name:
            raise _Bad(f"missing field {name!r}")
        try:
            present = obj.HasField(name)
        except ValueError:  # repeated fields and proto3 scalars have no presence: their default is a value
            present = True
        if not present:
            raise _Bad(f"missing field {name!r}")
        return getattr(obj, name)
    if not hasattr(obj, name):
        raise _Bad(f"missing field {name!r}")
    return getattr(obj, name)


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


def _sequence(obj: Any, name: str) -> Any:
    v = _field(obj, name)
    if isinstance(v, (str, bytes, bytearray, dict)) or not hasattr(v, "__len__"):
        raise _Bad(f"field {name!r} must be a list")
    return v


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


@dataclass(frozen=True)
class _Layout:
    """Where a message keeps its stamp and frame: Foxglove messages at the top, ROS ones in a header."""

    foxglove: bool
    encoding: str

    def stamp(self, obj: Any) -> int:
        t = _field(obj, "timestamp") if self.foxglove else _field(_field(obj, "header"), "stamp")
        sec, nsec = TIME_FIELDS[self.encoding]
        return _int(t, sec, 0, MAX_SEC) * 1_000_000_000 + _int(t, nsec, 0, 999_999_999)

    def frame(self, obj: Any) -> str:
        return _str(obj if self.foxglove else _field(obj, "header"), "frame_id")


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


def _parse(kind: str, at: _Layout, obj: Any):
    """One decoded message (a JSON object, protobuf, ROS 1 or ROS 2 message) -> the normalised record(s)."""
    if kind in CAMERA_KINDS:
        return ImageMessage(at.stamp(obj), at.frame(obj), _str(obj, "format"), _image_bytes(obj, at.encoding))
    if kind == "pose_in_frame":
        pose = _field(obj, "pose")
        return PoseMessage(
            at.stamp(obj),
            at.frame(obj),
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
            at.stamp(obj),
            at.frame(obj),
            child,
            _vec3(_field(pose, "position")),
            _quat(_field(pose, "orientation")),
            linear,
            angular,
        )
    if kind == "transform":
        return TransformMessage(
            at.stamp(obj),
            _str(obj, "parent_frame_id"),
            _str(obj, "child_frame_id"),
            _vec3(_field(obj, "translation")),
            _quat(_field(obj, "rotation")),
        )
    if kind in ("transforms", "tf"):
        items = _sequence(obj, "transforms")
        if kind == "transforms":
            return [_parse("transform", at, t) for t in items]
        return [
            TransformMessage(
                at.stamp(t),
                at.frame(t),
                _str(t, "child_frame_id"),
                _vec3(_field(_field(t, "transform"), "translation")),
                _quat(_field(_field(t, "transform"), "rotation")),
            )
            for t in items
        ]
    if kind in ("calibration", "camera_info"):
        return CalibrationMessage(
            at.stamp(obj),
            at.frame(obj),
            _int(obj, "width", 0, MAX_PIXELS),
            _int(obj, "height", 0, MAX_PIXELS),
            _numbers(obj, "k" if at.encoding == "cdr" else "K", 9),  # ROS 2 lower-cased the matrices
        )
    raise _Bad(f"no parser for {kind}")


class _NoDecoderPackage(Exception):
    pass


@lru_cache(maxsize=256)
def _binary_decoder(encoding: str, name: str, schema_encoding: str, data: bytes) -> Callable[[bytes], Any]:
    """The official decoder package's decoder for one schema, shared by every file that has it.

    Cached on the schema's bytes: building it compiles the definition (ROS 1 even imports generated
    code), which a corpus of many recordings of the same types should do once.
    """
    module_name, package = BINARY_DECODERS[encoding]
    try:
        module = importlib.import_module(module_name)
    except ImportError:
        raise _NoDecoderPackage(package) from None
    schema = Schema(id=0, name=name, encoding=schema_encoding, data=data)
    decoder = module.DecoderFactory().decoder_for(encoding, schema)
    if decoder is None:
        raise ValueError(f"{package} does not decode {encoding} with {schema_encoding}")
    return decoder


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
                f"{schema_encoding!r} (this reader decodes json with jsonschema, protobuf with protobuf, "
                "cdr with ros2msg and ros1 with ros1msg)",
            )
        if schema is None or schema_kind(schema.name) is None:
            name = "no schema" if schema is None else f"schema {schema.name!r}"
            raise DawnDataError(
                path, f"topic {channel.topic}: {name} is not a message type this reader knows"
            )
        self.encoding = encoding
        self.kind = schema_kind(schema.name)
        self.schema_name = schema.name
        self._layout = _Layout(schema.name.startswith("foxglove."), encoding)
        if self.kind == "video" and not self._layout.foxglove:
            raise DawnDataError(path, f"topic {channel.topic}: {schema.name} is not foxglove.CompressedVideo")
        self._binary: Callable[[bytes], Any] | None = None
        if encoding in BINARY_DECODERS:
            try:
                self._binary = _binary_decoder(encoding, schema.name, schema.encoding, bytes(schema.data))
            except _NoDecoderPackage as e:
                raise DawnDataError(
                    path,
                    f"topic {channel.topic}: {encoding} messages need the {e} package "
                    "(pip install 'dawn-toolkit[mcap]')",
                ) from None
            except Exception as e:  # noqa: BLE001 - any failure to parse the definition is the file's fault
                problem = f"message definition does not parse ({type(e).__name__}: {e})"
                raise DawnDataError(path, f"topic {channel.topic}: {problem}") from None
        # ROS 2 poses are read straight from their bytes, once the channel's first message read so
        # gives what the generic decoder gives (dawn_data.sources.mcap.cdr_poses)
        self._direct: Callable[[bytes], Any] | None = None
        self._direct_checked = False
        if encoding == "cdr" and self.kind in cdr_poses.KINDS:
            self._direct = functools.partial(cdr_poses.read_message, self.kind)

    def _generic(self, data: bytes) -> Any:
        try:
            return self._binary(data)
        except Exception as e:  # noqa: BLE001 - the binary decoders raise many types on bad bytes
            raise _Bad(
                f"{self.encoding} payload does not decode as {self.schema_name} ({type(e).__name__}: {e})"
            ) from None

    def _first_direct(self, direct: Any, data: bytes) -> Any:
        """The channel's first directly read message, checked against the generic decoder's."""
        self._direct_checked = True
        generic = self._generic(data)
        try:
            same = _parse(self.kind, self._layout, direct) == _parse(self.kind, self._layout, generic)
        except _Bad:
            same = False
        if not same:
            self._direct = None
        return generic

    def __call__(self, data: bytes, log_time: int = 0):
        try:
            if self._binary is not None:
                obj = self._direct(data) if self._direct is not None else None
                if obj is not None and not self._direct_checked:
                    obj = self._first_direct(obj, data)
                if obj is None:
                    obj = self._generic(data)
            else:
                try:
                    obj = json.loads(data)
                except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
                    raise _Bad(f"payload is not JSON ({e})") from None
                if not isinstance(obj, dict):
                    raise _Bad("JSON payload is not an object")
            return _parse(self.kind, self._layout, obj)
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
