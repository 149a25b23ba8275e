"""ROS 2 pose messages read straight from their CDR bytes give what the generic decoder gives."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dawn_data.errors import DawnDataError
from dawn_data.sources.mcap import cdr_poses
from dawn_data.sources.mcap.messages import _parse
from dawn_data.synth import mcap_format as fmt
from tests.fixtures.mcap_messages import PROPS, T0_NS, frame_ids, quats, ros_codec, ros_stamps, vec3

NAMES = {
    "pose_stamped": "geometry_msgs/msg/PoseStamped",
    "pose_cov_stamped": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "odometry": "nav_msgs/msg/Odometry",
}


def _message(kind: str, stamp: int, frame: str, child: str, p, q, linear, angular) -> dict:
    if kind == "odometry":
        return fmt.ros_odometry(stamp, frame, child, p, q, linear, angular)
    message = fmt.ros_pose_stamped(stamp, frame, p, q)
    if kind == "pose_cov_stamped":
        message["pose"] = {"pose": message["pose"], "covariance": [float(i) for i in range(36)]}
    return message


def _both(decoder, kind: str, data: bytes):
    """(the direct read, the generic decoder's), each normalised by the reader's own parser."""
    direct = cdr_poses.read_message(kind, data)
    assert direct is not None
    return _parse(kind, decoder._layout, direct), _parse(kind, decoder._layout, decoder._binary(data))


@PROPS
@given(
    kind=st.sampled_from(sorted(NAMES)),
    stamp=ros_stamps,
    frame=frame_ids,
    child=frame_ids,
    p=vec3,
    q=quats,
    linear=vec3,
    angular=vec3,
)
def test_direct_read_equals_the_generic_decoder(kind, stamp, frame, child, p, q, linear, angular):
    # frame ids of every length move the doubles behind them through every alignment
    decoder, data = ros_codec("cdr", NAMES[kind], _message(kind, stamp, frame, child, p, q, linear, angular))
    direct, generic = _both(decoder, kind, data)
    assert direct == generic
    assert direct.stamp_ns == stamp and direct.frame_id == frame
    assert direct.position == tuple(float(v) for v in p)
    if kind == "odometry":
        assert direct.child_frame_id == child and direct.linear == tuple(float(v) for v in linear)


@pytest.mark.parametrize("kind", sorted(NAMES))
def test_what_is_not_read_directly_goes_to_the_generic_decoder(kind):
    decoder, data = ros_codec(
        "cdr",
        NAMES[kind],
        _message(kind, T0_NS, "map", "base", (1, 2, 3), (0, 0, 0, 1), (1, 0, 0), (0, 0, 1)),
    )
    big_endian = data[:1] + b"\x00" + data[2:]
    assert cdr_poses.read_message(kind, big_endian) is None
    for cut in (3, 8, len(data) // 2, len(data) - 1):
        assert cdr_poses.read_message(kind, data[:cut]) is None
        with pytest.raises(DawnDataError, match="does not decode"):
            decoder(data[:cut], 7)
    # values the checks refuse are refused the same way on either path
    zero = _message(kind, T0_NS, "map", "base", (1, 2, 3), (0, 0, 0, 0), (1, 0, 0), (0, 0, 1))
    _, payload = ros_codec("cdr", NAMES[kind], zero)
    with pytest.raises(DawnDataError, match="zero length"):
        decoder(payload, 7)
    assert cdr_poses.read_message(kind, payload) is not None


def test_a_channel_whose_first_message_reads_differently_keeps_to_the_generic_decoder():
    from pathlib import Path

    from mcap.records import Channel, Schema

    from dawn_data.sources.mcap.messages import ChannelDecoder

    name = NAMES["pose_stamped"]
    schema = Schema(id=1, name=name, encoding="ros2msg", data=fmt.ROS2_DEFINITIONS[name].encode())
    channel = Channel(id=1, topic="/pose", message_encoding="cdr", schema_id=1, metadata={})
    _, data = ros_codec(
        "cdr", name, _message("pose_stamped", T0_NS, "map", "", (1, 2, 3), (0, 0, 0, 1), None, None)
    )
    decoder = ChannelDecoder(Path("rec.mcap"), channel, schema)
    assert decoder(data).position == (1.0, 2.0, 3.0) and decoder._direct is not None
    # a type of the same name with another layout: here the direct read is told a wrong position
    shifted = ChannelDecoder(Path("rec.mcap"), channel, schema)
    shifted._direct = lambda payload: _shift(cdr_poses.read_message("pose_stamped", payload))
    assert shifted(data).position == (1.0, 2.0, 3.0)
    assert shifted._direct is None


def _shift(msg):
    msg.pose.position.x += 1.0
    return msg


def test_the_covariance_is_skipped_not_read():
    # the direct read takes the pose and twist from their offsets: covariance values never move them
    decoder, data = ros_codec(
        "cdr",
        NAMES["odometry"],
        _message("odometry", T0_NS, "map", "base", (1, 2, 3), (0, 0, 0, 1), (4, 5, 6), (7, 8, 9)),
    )
    generic = decoder._binary(data)
    n = len(data)
    covariance_at = n - 36 * 8  # the twist covariance closes the message
    changed = data[:covariance_at] + struct.pack("<36d", *range(36)) + data[covariance_at + 36 * 8 :]
    direct = _parse("odometry", decoder._layout, cdr_poses.read_message("odometry", changed))
    assert direct == _parse("odometry", decoder._layout, generic)
    assert direct.angular == (7.0, 8.0, 9.0)
