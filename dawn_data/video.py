"""H.264 MP4 video I/O with PyAV, addressed by frame index.

Frame k of a log is the k-th frame of its video: the writer stamps frame k with pts = k in a
time base of 1/fps, and encodes without B-frames so decode order equals presentation order.
The reader seeks to the keyframe at or before the wanted pts and decodes forward, which makes
random access frame-exact (tests/data/test_video.py) while keeping sequential reads cheap. Colour
conversion runs on the calling thread (threads=1): a scaler thread pool would not survive a fork
into DataLoader workers.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from dawn_data.errors import DawnDataError
from dawn_data.staging import temporary_sibling

DEFAULT_CODEC = "libx264"
DEFAULT_GOP = 8
# Decoding up to this many frames forward is cheaper than a seek + keyframe decode.
SEEK_DISTANCE = 2 * DEFAULT_GOP

_decode_threads = 0  # threads per decoder; 0: the codec's choice, one per core


def set_decode_threads(count: int) -> int:
    """Threads each decoder opened from now on may use (0: one per core); returns the previous count.

    Processes that convert in parallel set 1: the cores are theirs to share, and every decoder
    also running a thread per core would only make them take turns."""
    global _decode_threads
    if count < 0:
        raise ValueError(f"decoder threads must be >= 0, got {count}")
    previous, _decode_threads = _decode_threads, count
    return previous


def threaded_decoding(stream: av.video.stream.VideoStream) -> None:
    """Let `stream` decode on frame and slice threads, as many as `set_decode_threads` allows."""
    stream.thread_type = "AUTO"
    stream.thread_count = _decode_threads


class VideoWriter:
    """Write RGB frames (H, W, 3) uint8 to an MP4; the file appears only on successful close."""

    def __init__(
        self,
        path: str | Path,
        fps: float,
        width: int,
        height: int,
        codec: str = DEFAULT_CODEC,
        crf: int = 20,
        gop: int = DEFAULT_GOP,
    ) -> None:
        if width % 2 or height % 2:
            raise ValueError(f"video size must be even for yuv420p, got {width}x{height}")
        self.path = Path(path)
        self.tmp = temporary_sibling(self.path)
        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self.width, self.height = width, height
        self._container = av.open(str(self.tmp), mode="w", format="mp4")
        rate = Fraction(fps).limit_denominator(1000)
        stream = self._container.add_stream(codec, rate=rate)
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        stream.time_base = 1 / rate
        # Single-threaded and fixed options so the same frames always give the same bytes (resume
        # must reproduce files exactly); no B-frames so that pts order = decode order. No look-ahead
        # (rate control, macroblock tree, scene cuts): frame k is then encoded from frames 0..k
        # only, so the pixels a model reads up to an anchor do not depend on the frames after it.
        stream.thread_count = 1
        stream.options = {"crf": str(crf), "g": str(gop), "bf": "0", "threads": "1"}
        if codec == "libx264":
            stream.options["x264-params"] = (
                "sliced-threads=0:lookahead-threads=1:rc-lookahead=0:mbtree=0:scenecut=0:sync-lookahead=0"
            )
        self._stream = stream
        self._count = 0
        # Strip encoder/creation-time metadata that would make bytes differ between runs.
        self._container.metadata["encoder"] = ""

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"expected ({self.height}, {self.width}, 3) uint8, got {frame.shape} {frame.dtype}"
            )
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        vf.pts = self._count
        self._count += 1
        for packet in self._stream.encode(vf):
            self._container.mux(packet)

    def close(self) -> int:
        """Flush, close and rename into place; returns the number of frames written."""
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        os.replace(self.tmp, self.path)
        return self._count

    def abort(self) -> None:
        try:
            self._container.close()
        except Exception:  # noqa: BLE001 - the file is discarded anyway
            pass
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float, **kwargs) -> int:
    """Encode all `frames` (RGB uint8, same size) to `path`; returns the frame count."""
    it = iter(frames)
    first = next(it)
    with VideoWriter(path, fps, first.shape[1], first.shape[0], **kwargs) as w:
        w.write(first)
        for f in it:
            w.write(f)
    return w._count


class VideoReader:
    """Frame-exact random access into an MP4 written by VideoWriter (or any CFR video)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DawnDataError(self.path, "video file does not exist")
        try:
            self._container = av.open(str(self.path))
            self._stream = self._container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as e:
            raise DawnDataError(self.path, f"cannot open video: {e}") from e
        threaded_decoding(self._stream)
        self._next_pts: int | None = None  # pts the decoder will produce next without seeking
        self._decoder = None
        self._frame_pts_step = self._pts_step()

    def _pts_step(self) -> int:
        s = self._stream
        rate = s.average_rate or s.guessed_rate
        if not rate:
            return 1
        return max(1, round(1 / (float(rate) * float(s.time_base))))

    def __len__(self) -> int:
        n = self._stream.frames
        if n:
            return int(n)
        return self.count_frames()

    def count_frames(self) -> int:
        """Count frames by demuxing (no decode); robust when the header has no count."""
        with av.open(str(self.path)) as c:
            return sum(1 for p in c.demux(c.streams.video[0]) if p.size > 0)

    def _frames_from(self, pts: int):
        self._container.seek(pts, stream=self._stream, backward=True, any_frame=False)
        for packet in self._container.demux(self._stream):
            yield from packet.decode()

    def read(self, indices: Sequence[int]) -> np.ndarray:
        """Frames at `indices` (any order, repeats allowed) -> (len(indices), H, W, 3) uint8 RGB."""
        n = len(self)
        wanted = sorted(set(int(i) for i in indices))
        if wanted and (wanted[0] < 0 or wanted[-1] >= n):
            raise DawnDataError(self.path, f"frame index out of range 0..{n - 1}: {wanted[0]}..{wanted[-1]}")
        step = self._frame_pts_step
        start_pts = self._stream.start_time or 0
        got: dict[int, np.ndarray] = {}
        pos = 0
        while pos < len(wanted):
            target = wanted[pos]
            decoder = self._frames_from(start_pts + target * step)
            try:
                for frame in decoder:
                    k = round((frame.pts - start_pts) / step)
                    if k < target:
                        continue
                    if k == wanted[pos]:
                        got[k] = frame.to_ndarray(format="rgb24", threads=1)
                        pos += 1
                    # Stop when done, when a wanted frame was skipped, or when the next one is far
                    # enough ahead that seeking is cheaper than decoding the run in between.
                    if pos == len(wanted) or k >= wanted[pos] or wanted[pos] - k > SEEK_DISTANCE:
                        break
            finally:
                decoder.close()
            if target not in got:
                raise DawnDataError(self.path, f"frame {target} could not be decoded")
        if not len(indices):
            return np.zeros((0, 0, 0, 3), np.uint8)
        return np.stack([got[int(i)] for i in indices])

    def iter_frames(self):
        """All frames in order (sequential decode), as RGB arrays."""
        self._container.seek(0, stream=self._stream)
        for frame in self._container.decode(self._stream):
            yield frame.to_ndarray(format="rgb24", threads=1)

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
