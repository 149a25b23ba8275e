"""H.264 frames of foxglove.CompressedVideo messages: keyframes, and decoding them in order with PyAV.

Each message holds one frame as Annex B NAL units; a keyframe is an IDR picture that carries its
SPS and PPS, so decoding can start there. A frame is decoded by feeding the messages from the
latest keyframe at or before it, in order, one picture out per message: nothing after the frame
is read. B-frames (which a decoder can only output after a later picture arrives) are refused,
as the Foxglove schema forbids them.
"""

from __future__ import annotations

from dataclasses import dataclass

import av
import numpy as np

VIDEO_FORMATS = ("h264",)
_IDR, _SLICE, _SPS, _PPS = 5, 1, 7, 8
_B_SLICES = (1, 6)  # slice_type values of B slices (6 = all slices of the picture are B)


class VideoError(ValueError):
    """A video message that does not decode; the reader adds the file, topic and log time."""


@dataclass(frozen=True)
class FrameInfo:
    keyframe: bool  # an IDR picture with its SPS and PPS: decoding may start here
    b_frame: bool


def nal_unit_types(data: bytes) -> list[tuple[int, int]]:
    """(nal_unit_type, offset of the NAL header byte) of every NAL unit in Annex B data."""
    out = []
    i = data.find(b"\x00\x00\x01")
    while i >= 0 and i + 3 < len(data):
        out.append((data[i + 3] & 0x1F, i + 3))
        i = data.find(b"\x00\x00\x01", i + 3)
    return out


class _Bits:
    """Exp-Golomb reader over a NAL unit's payload (emulation prevention bytes removed)."""

    def __init__(self, data: bytes) -> None:
        self.data = data.replace(b"\x00\x00\x03", b"\x00\x00")
        self.pos = 0

    def bit(self) -> int:
        if self.pos >= 8 * len(self.data):
            raise VideoError("slice header ends early")
        b = (self.data[self.pos >> 3] >> (7 - (self.pos & 7))) & 1
        self.pos += 1
        return b

    def ue(self) -> int:
        zeros = 0
        while self.bit() == 0:
            zeros += 1
            if zeros > 31:
                raise VideoError("malformed slice header")
        value = 1
        for _ in range(zeros):
            value = (value << 1) | self.bit()
        return value - 1


def h264_frame_info(data: bytes) -> FrameInfo:
    """What one message's H.264 access unit is; VideoError if it holds no picture."""
    units = nal_unit_types(data)
    types = {t for t, _ in units}
    slices = [(t, at) for t, at in units if t in (_SLICE, _IDR)]
    if not slices:
        raise VideoError("holds no H.264 picture (no slice NAL unit in Annex B format)")
    b_frame = False
    for _, at in slices:
        bits = _Bits(data[at + 1 : at + 17])
        bits.ue()  # first_mb_in_slice
        b_frame |= bits.ue() in _B_SLICES
    return FrameInfo(keyframe=_IDR in types and _SPS in types and _PPS in types, b_frame=b_frame)


def frame_info(fmt: str, data: bytes) -> FrameInfo:
    if fmt.lower() not in VIDEO_FORMATS:
        known = ", ".join(VIDEO_FORMATS)
        raise VideoError(f"has unsupported video format {fmt!r} (this reader decodes {known})")
    return h264_frame_info(data)


class VideoDecoder:
    """One decoder run: fed one message after another from a keyframe, returns each picture."""

    def __init__(self) -> None:
        self._ctx = av.CodecContext.create("h264", "r")
        self._ctx.thread_count = 1  # frame threads would hold pictures back for later packets
        self._ctx.flags |= av.codec.context.Flags.low_delay
        self._ctx.options = {"err_detect": "explode"}  # a damaged picture is an error, not concealed

    def decode(self, data: bytes, ordinal: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the picture in `data`, the `ordinal`-th message of the stream."""
        packet = av.Packet(data)
        packet.pts = ordinal
        try:
            frames = self._ctx.decode(packet)
        except av.error.FFmpegError as e:
            raise VideoError(f"does not decode as H.264 ({e})") from None
        if len(frames) != 1 or frames[0].pts != ordinal:
            raise VideoError(
                f"decodes to {len(frames)} pictures, one expected (a partial frame, or frames out of order)"
            )
        return np.ascontiguousarray(frames[0].to_ndarray(format="rgb24"))
