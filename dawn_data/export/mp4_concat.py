"""Joining per-log MP4s back to back into one file, frame-exact.

The unified dataset's videos come from one encoder configuration (H.264, no B-frames, the same size
and rate), so their compressed packets can be copied as they are: frame j of the i-th input becomes
frame `offset_i + j` of the output, stamped in a time base of 1/fps. No pixel is re-encoded. Inputs
that cannot be joined that way (different codec parameters, reordered frames) are decoded and
encoded again instead, which costs time and a little quality but keeps every frame in place.
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import av

from dawn_data.errors import DawnDataError
from dawn_data.video import VideoReader, VideoWriter


def _signature(path: Path) -> tuple:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        ctx = s.codec_context
        return (ctx.name, s.width, s.height, ctx.pix_fmt, bytes(ctx.extradata or b""))


def _packets(path: Path):
    """The frame packets of a file in decode order (the demuxer's final empty packet left out)."""
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        for packet in c.demux(stream):
            if packet.size == 0 or packet.dts is None:
                continue
            yield packet


def _copyable(inputs: list[Path]) -> bool:
    first = _signature(inputs[0])
    if any(_signature(p) != first for p in inputs[1:]):
        return False
    # Copying renumbers packets in decode order, which is display order only without B-frames.
    return all(p.pts == p.dts for path in inputs for p in _packets(path))


def concat_mp4(inputs: list[Path], out: Path, fps: int) -> list[int]:
    """Write `out` = the inputs played one after another; returns each input's frame count.

    The file is written to a temporary sibling and renamed into place.
    """
    if not inputs:
        raise ValueError("concat_mp4 needs at least one input video")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        counts = _copy(inputs, tmp, fps) if _copyable(inputs) else _reencode(inputs, tmp, fps)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return counts


def _copy(inputs: list[Path], tmp: Path, fps: int) -> list[int]:
    counts = []
    frame_time = Fraction(1, fps)
    with av.open(str(inputs[0])) as first:
        template = first.streams.video[0]
        container = av.open(str(tmp), mode="w", format="mp4", options={"movflags": "faststart"})
        try:
            stream = container.add_stream_from_template(template)
            container.metadata["encoder"] = ""  # no library version in the bytes
            offset = 0
            for path in inputs:
                n = 0
                for packet in _packets(path):
                    packet.pts = packet.dts = offset + n
                    packet.duration = 1
                    packet.time_base = frame_time
                    packet.stream = stream
                    container.mux(packet)
                    n += 1
                if n == 0:
                    raise DawnDataError(path, "video has no frames")
                counts.append(n)
                offset += n
        finally:
            container.close()
    return counts


def _reencode(inputs: list[Path], tmp: Path, fps: int) -> list[int]:
    counts = []
    writer = None
    try:
        for path in inputs:
            n = 0
            with VideoReader(path) as reader:
                for frame in reader.iter_frames():
                    if writer is None:
                        writer = VideoWriter(tmp, fps, frame.shape[1], frame.shape[0])
                    writer.write(frame)
                    n += 1
            if n == 0:
                raise DawnDataError(path, "video has no frames")
            counts.append(n)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    writer.close()
    return counts
