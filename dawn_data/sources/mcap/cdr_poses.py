"""ROS 2 pose messages (CDR) read straight from their bytes.

The first pass over a recording decodes every pose message (often 50-100 Hz), and the generic ROS 2
decoder reads each field in Python, spending most of an Odometry message on its two 36-double
covariance matrices, which this reader never uses. The three pose types have fixed layouts, so
their fields are unpacked here at known offsets:

    geometry_msgs/PoseStamped               header, pose
    geometry_msgs/PoseWithCovarianceStamped header, pose, covariance[36]
    nav_msgs/Odometry                       header, child_frame_id, pose, covariance[36],
                                            twist (linear, angular), covariance[36]

with header = stamp (int32 sec, uint32 nanosec), frame_id (string). CDR aligns every primitive to
its size, counted from the end of the 4-byte encapsulation header; a string is a uint32 length
(the terminating NUL included) and its bytes. Only little-endian plain CDR is read here. Anything
else (big-endian, a payload too short for its layout) returns None, and the caller decodes the message
the generic way, which names the problem. What is read is returned as the generic decoder's
message object would hold it (the fields the reader uses, by the same names), so that the same
checks and normalisation (`messages._parse`) apply to both. `ChannelDecoder` also checks
the first message of each channel against the generic decoder and keeps to the generic one if they
differ (a recording whose type of that name has another definition).
"""

from __future__ import annotations

import struct
from types import SimpleNamespace

KINDS = ("pose_stamped", "pose_cov_stamped", "odometry")
_CDR_LE = 1
_HEADER = 4  # encapsulation header: alignment counts from its end
_TIME = struct.Struct("<iI").unpack_from
_LENGTH = struct.Struct("<I").unpack_from
_POSE = struct.Struct("<7d").unpack_from  # position x, y, z; orientation x, y, z, w
_TWIST = struct.Struct("<6d").unpack_from  # linear x, y, z; angular x, y, z
_COVARIANCE = 36 * 8


def _aligned(offset: int, size: int) -> int:
    rest = (offset - _HEADER) % size
    return offset + size - rest if rest else offset


def _string(data: bytes, offset: int) -> tuple[str, int]:
    offset = _aligned(offset, 4)
    (length,) = _LENGTH(data, offset)
    offset += 4
    if offset + length > len(data):
        raise ValueError("string runs past the payload")
    # as the generic decoder: a length of 0 or 1 is the empty string, else the NUL is dropped
    text = data[offset : offset + length - 1].decode("utf-8") if length > 1 else ""
    return text, offset + length


def _vector(x: float, y: float, z: float) -> SimpleNamespace:
    return SimpleNamespace(x=x, y=y, z=z)


def read_message(kind: str, data: bytes) -> SimpleNamespace | None:
    """One CDR message of `kind` (one of KINDS) as the generic decoder's object, or None where it is
    not read here."""
    if len(data) < _HEADER or data[1] != _CDR_LE:
        return None
    try:
        sec, nanosec = _TIME(data, _HEADER)
        frame, offset = _string(data, _HEADER + 8)
        msg = SimpleNamespace(
            header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame)
        )
        if kind == "odometry":
            msg.child_frame_id, offset = _string(data, offset)
        offset = _aligned(offset, 8)
        x, y, z, qx, qy, qz, qw = _POSE(data, offset)
        offset += 56
        pose = SimpleNamespace(position=_vector(x, y, z), orientation=SimpleNamespace(x=qx, y=qy, z=qz, w=qw))
        if kind == "pose_stamped":
            msg.pose = pose
        else:
            msg.pose = SimpleNamespace(pose=pose)
            offset += _COVARIANCE
        if kind == "odometry":
            lx, ly, lz, ax, ay, az = _TWIST(data, offset)
            msg.twist = SimpleNamespace(
                twist=SimpleNamespace(linear=_vector(lx, ly, lz), angular=_vector(ax, ay, az))
            )
            offset += 48 + _COVARIANCE
    except (struct.error, UnicodeDecodeError, ValueError):
        return None
    return msg if offset <= len(data) else None
