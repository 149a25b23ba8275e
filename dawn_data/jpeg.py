"""Reading source JPEG frames strictly: a damaged file is bad input, never a grey picture.

A frame that the converter will shrink is decoded at the smallest of libjpeg's DCT-domain scales
(1/2, 1/4, 1/8: OpenCV's reduced read modes) that still covers the size it is shrunk to, which
skips most of the inverse DCT, chroma upsampling and colour conversion, and then resized the
rest of the way. Measured on a 1600x900 texture with a photograph's 1/f spectrum (tests/data/test_jpeg.py):
the 1/2 and 1/4 decodes equal a full decode + area average to that size at 42 and 46 dB PSNR;
the whole path to 512x256 differs from a full decode + one resize by 2.5 grey levels on average
(38 dB, max 17), which is what resizing in two steps costs by itself (a full decode resized to
800x450 and then to 512x288 differs as much), and less than the H.264 encoder then changes the
frame by itself (31-36 dB at crf 20, on that texture and on a photograph).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dawn_data.errors import DawnDataError
from dawn_data.image import cover_scaled_size, resize_cover

# Denominators libjpeg can decode at directly, largest first, with OpenCV's read mode for each.
# Orientation tags are ignored: intrinsics describe the sensor's pixel grid, which is the stored one.
_FLAGS = {
    8: cv2.IMREAD_REDUCED_COLOR_8,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    1: cv2.IMREAD_COLOR,
}
# Start-of-frame markers (baseline, extended, progressive, lossless, arithmetic); C4, C8 and CC
# share the range but are DHT, JPG and DAC.
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the start-of-frame header, or None where the header has none before
    the image data (or the bytes are not a JPEG)."""
    i, n = 2, len(data)
    if not data.startswith(b"\xff\xd8"):
        return None
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image or scan data before any frame header
            return None
        if marker in _SOF:
            if i + 9 > n:
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return (width, height) if width and height else None
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def reduced_scale(width: int, height: int, need_w: int, need_h: int) -> int:
    """The largest libjpeg denominator s with (width / s, height / s) exact and at least (need_w, need_h).

    Exact division keeps the reduced image's pixel grid a uniform scaling of the full one, so
    the intrinsics of the full-size path hold unchanged.
    """
    for s in (8, 4, 2):
        if width % s == 0 and height % s == 0 and width // s >= need_w and height // s >= need_h:
            return s
    return 1


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DawnDataError(path, "image file is missing") from None
    except OSError as exc:
        raise DawnDataError(path, f"cannot read image: {exc.strerror or exc}") from exc
    return data


def _check_markers(data: bytes, where: str | Path) -> None:
    # libjpeg decodes a truncated file into a partly grey image with a warning only: require the
    # start and end-of-image markers (some writers pad after the end marker).
    if not data.startswith(b"\xff\xd8") or not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise DawnDataError(where, "corrupt or truncated JPEG (missing start or end marker)")


def _check_size(path: str | Path, got: tuple[int, int], size: tuple[int, int] | None) -> None:
    if size is not None and tuple(got) != tuple(size):
        raise DawnDataError(path, f"image is {got[0]}x{got[1]}, the metadata says {size[0]}x{size[1]}")


def _decode_bgr(data: bytes, path: str | Path, scale: int = 1) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _FLAGS[scale] | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise DawnDataError(path, "corrupt JPEG (cannot be decoded)")
    return bgr


def read_jpeg(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a JPEG; `size` = the (width, height) the source's metadata promises."""
    path = Path(path)
    data = _read_bytes(path)
    _check_markers(data, path)
    bgr = _decode_bgr(data, path)
    _check_size(path, (bgr.shape[1], bgr.shape[0]), size)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_jpeg_size(path: Path) -> tuple[int, int]:
    """(width, height) of a JPEG from its header, without decoding it."""
    path = Path(path)
    data = _read_bytes(path)
    _check_markers(data, path)
    got = jpeg_size(data)
    if got is None:
        return tuple(_decode_bgr(data, path).shape[1::-1])
    return got


def cover_jpeg(path: Path, dst_w: int, dst_h: int, size: tuple[int, int] | None = None) -> np.ndarray:
    """(dst_h, dst_w, 3) uint8 RGB: what resize_cover(read_jpeg(path, size), dst_w, dst_h) gives,
    decoded at the smallest scale that covers the resize (module docstring)."""
    path = Path(path)
    return cover_jpeg_bytes(_read_bytes(path), path, dst_w, dst_h, size)


def cover_jpeg_bytes(
    data: bytes, where: str | Path, dst_w: int, dst_h: int, size: tuple[int, int] | None = None
) -> np.ndarray:
    """cover_jpeg for JPEG bytes already in memory (an image message); `where` names them in errors."""
    _check_markers(data, where)
    full = jpeg_size(data)
    scale = 1
    if full is not None:
        _check_size(where, full, size)
        scale = reduced_scale(*full, *cover_scaled_size(*full, dst_w, dst_h))
    bgr = _decode_bgr(data, where, scale)
    got = (bgr.shape[1] * scale, bgr.shape[0] * scale)
    if full is None:
        _check_size(where, got, size)
    elif got != full:
        raise DawnDataError(where, f"image decodes as {got[0]}x{got[1]}, its header says {full[0]}x{full[1]}")
    return cv2.cvtColor(resize_cover(bgr, dst_w, dst_h, full_size=got), cv2.COLOR_BGR2RGB)


class JpegImage:
    """A frame's lazy image loader (FrameRecord.image) that pickles, so that a record read in one
    process can be converted in another; `cover` is the converter's cheaper path to the resized frame."""

    __slots__ = ("path", "size")

    def __init__(self, path: Path, size: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.size = None if size is None else (int(size[0]), int(size[1]))

    def __call__(self) -> np.ndarray:
        return read_jpeg(self.path, self.size)

    def cover(self, dst_w: int, dst_h: int) -> np.ndarray:
        return cover_jpeg(self.path, dst_w, dst_h, self.size)

    def __getstate__(self) -> tuple:
        return (self.path, self.size)

    def __setstate__(self, state: tuple) -> None:
        self.path, self.size = state

    def __repr__(self) -> str:
        return f"JpegImage({str(self.path)!r}, {self.size})"


def jpeg_loader(path: Path, size: tuple[int, int] | None = None) -> JpegImage:
    """A lazy () -> RGB loader for FrameRecord.image."""
    return JpegImage(path, size)
