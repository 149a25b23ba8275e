"""Shared pieces of the MCAP tests: a time origin, small JPEGs, and the message-field strategies."""

from __future__ import annotations

import math

import cv2
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from dawn_data.convert import ConvertOptions

OUT = ConvertOptions(width=256, height=128)
T0_NS = 1_600_000_000 * 10**9


def jpeg(value: int = 90, w: int = 32, h: int = 16) -> bytes:
    """A small JPEG whose pixels depend on `value`."""
    img = np.full((h, w, 3), value, np.uint8)
    img[:, : w // 2, 2] = 255 - value
    return cv2.imencode(".jpg", img)[1].tobytes()


def ms(*offsets: float) -> list[int]:
    """Stamps (ns) `offsets` milliseconds after T0_NS."""
    return [T0_NS + int(round(m * 1e6)) for m in offsets]


def unit(q):
    n = math.sqrt(sum(v * v for v in q))
    return tuple(v / n for v in q)


stamps = st.integers(0, (2**32 - 1) * 10**9 + 999_999_999)  # foxglove: uint32 seconds
ros_stamps = st.integers(0, (2**31 - 1) * 10**9 + 999_999_999)  # ROS 2: int32 seconds
ros1_stamps = st.integers(0, (2**32 - 1) * 10**9 + 999_999_999)  # ROS 1 time: uint32 seconds
reals = st.floats(-1e7, 1e7, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(reals, reals, reals)
quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: math.sqrt(sum(v * v for v in q)) > 1e-3)
frame_ids = st.text(max_size=16)
PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def channel_types(summary) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, message encoding, schema encoding) of a recording's summary."""
    return {
        c.topic: (
            summary.schemas[c.schema_id].name,
            c.message_encoding,
            summary.schemas[c.schema_id].encoding,
        )
        for c in summary.channels.values()
    }


_CODECS: dict[tuple[str, str], tuple] = {}


def ros_codec(encoding: str, name: str, message: dict, seq: int = 0):
    """(the reader's decoder for a channel of `name`, one message's bytes) as the official writer
    encodes it: `cdr` as mcap_ros2.writer.Writer (ROS 2), `ros1` as mcap_ros1.writer.Writer (ROS 1,
    the message in its ROS 1 spelling). `name` and `message` are the ROS 2 ones (ros_* builders)."""
    import io
    from pathlib import Path

    from mcap.records import Channel, Schema
    from mcap_ros2._dynamic import serialize_dynamic  # the encoder behind mcap_ros2.writer.Writer

    from dawn_data.sources.mcap import ChannelDecoder
    from dawn_data.synth import mcap_format as fmt

    ros1_name = name.replace("/msg/", "/")
    if (encoding, name) not in _CODECS:
        text = fmt.ROS2_DEFINITIONS[name] if encoding == "cdr" else fmt.ROS1_DEFINITIONS[ros1_name]
        schema_name = name if encoding == "cdr" else ros1_name
        schema = Schema(
            id=1, name=schema_name, encoding=f"{encoding.replace('cdr', 'ros2')}msg", data=text.encode()
        )
        channel = Channel(id=1, topic="/t", message_encoding=encoding, schema_id=1, metadata={})
        encode = serialize_dynamic(name, text)[name] if encoding == "cdr" else None
        _CODECS[encoding, name] = ChannelDecoder(Path("rec.mcap"), channel, schema), encode
    decoder, encode = _CODECS[encoding, name]
    if encode is not None:
        return decoder, encode(message)
    buffer = io.BytesIO()
    fmt.ros1_message(ros1_name, fmt.ros1_fields(message, seq)).serialize(buffer)
    return decoder, buffer.getvalue()
