"""Resizing source images to the dataset size, keeping the pinhole intrinsics consistent."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np


def cover_crop_params(src_w: int, src_h: int, dst_w: int, dst_h: int) -> tuple[float, int, int]:
    """Scale that makes the source cover the target, and the centre-crop offsets after scaling."""
    scale = max(dst_w / src_w, dst_h / src_h)
    new_w, new_h = round(src_w * scale), round(src_h * scale)
    return scale, (new_w - dst_w) // 2, (new_h - dst_h) // 2


def cover_scaled_size(src_w: int, src_h: int, dst_w: int, dst_h: int) -> tuple[int, int]:
    """(width, height) the source is scaled to before the centre crop."""
    scale = max(dst_w / src_w, dst_h / src_h)
    return round(src_w * scale), round(src_h * scale)


def resize_cover(
    image: np.ndarray, dst_w: int, dst_h: int, full_size: tuple[int, int] | None = None
) -> np.ndarray:
    """Scale to cover (dst_w, dst_h) preserving aspect ratio, then centre-crop: no distortion, no padding.

    `full_size` = the (width, height) of the source frame when `image` is a uniformly reduced
    decode of it (libjpeg's DCT scaling): scale and crop are then those of the full frame.
    """
    h, w = image.shape[:2]
    full_w, full_h = full_size or (w, h)
    scale, ox, oy = cover_crop_params(full_w, full_h, dst_w, dst_h)
    new_w, new_h = cover_scaled_size(full_w, full_h, dst_w, dst_h)
    interp = cv2.INTER_AREA if scale * full_w / w < 1 else cv2.INTER_LINEAR
    scaled = cv2.resize(image, (new_w, new_h), interpolation=interp) if (new_w, new_h) != (w, h) else image
    return np.ascontiguousarray(scaled[oy : oy + dst_h, ox : ox + dst_w])


def cover_frame(load: Callable[[], np.ndarray], dst_w: int, dst_h: int) -> np.ndarray:
    """A frame's image at the dataset size: the loader's own `cover(dst_w, dst_h)` where it has one
    (a cheaper decode of the same picture, e.g. `dawn_data.jpeg.JpegImage`), else resize_cover(load())."""
    cover = getattr(load, "cover", None)
    if cover is not None:
        return cover(dst_w, dst_h)
    return resize_cover(load(), dst_w, dst_h)


def resized_intrinsics(K: np.ndarray, src_w: int, src_h: int, dst_w: int, dst_h: int) -> np.ndarray:
    """The pinhole matrix of `resize_cover`'s output."""
    scale, ox, oy = cover_crop_params(src_w, src_h, dst_w, dst_h)
    out = np.array(K, dtype=np.float64).copy()
    out[0, 0] *= scale
    out[1, 1] *= scale
    out[0, 1] *= scale
    # Pixel centres map as (u + 0.5) * scale - 0.5 under cv2.resize.
    out[0, 2] = (out[0, 2] + 0.5) * scale - 0.5 - ox
    out[1, 2] = (out[1, 2] + 0.5) * scale - 0.5 - oy
    return out
