"""JPEG reading: the reduced-scale decode the converter uses against a full decode + the same resize."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from dawn_data.errors import DawnDataError
from dawn_data.image import cover_frame, resize_cover, resized_intrinsics
from dawn_data.jpeg import JpegImage, cover_jpeg, jpeg_size, read_jpeg, read_jpeg_size, reduced_scale

# The tolerances the module docstring states, measured on natural_texture at quality 90.
FIRST_STAGE_MIN_PSNR_DB = 40.0  # a 1/s decode against a full decode + area average to 1/s
MAX_MEAN_ABS = 3.0  # the whole path to 512x256 against a full decode + one resize
MIN_PSNR_DB = 36.0


def natural_texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """(h, w, 3) uint8 noise with a natural image's 1/f amplitude spectrum (detail at every scale,
    where a DCT-domain downscale and an area average differ most) and weaker colour than
    brightness contrast, as in photographs."""
    rng = np.random.default_rng(seed)
    f2 = np.fft.fftfreq(h)[:, None] ** 2 + np.fft.fftfreq(w)[None, :] ** 2
    f2[0, 0] = 1.0

    def field() -> np.ndarray:
        plane = np.real(np.fft.ifft2((rng.normal(size=(h, w)) + 1j * rng.normal(size=(h, w))) / np.sqrt(f2)))
        return (plane - plane.mean()) / plane.std()

    y, u, v = field(), 0.3 * field(), 0.3 * field()
    rgb = np.stack([y + 1.4 * v, y - 0.34 * u - 0.71 * v, y + 1.77 * u], -1) * 40 + 128
    return np.clip(rgb, 0, 255).astype(np.uint8)


def write_jpeg(path: Path, rgb: np.ndarray, quality: int = 90, progressive: bool = False) -> Path:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    assert ok
    path.write_bytes(data.tobytes())
    return path


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


@pytest.mark.parametrize("progressive", [False, True])
@pytest.mark.parametrize("size", [(1600, 900), (481, 303), (64, 8)])
def test_jpeg_size_reads_the_frame_header(tmp_path, size, progressive):
    rgb = np.random.default_rng(1).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    path = write_jpeg(tmp_path / "a.jpg", rgb, progressive=progressive)
    data = path.read_bytes()
    assert jpeg_size(data) == size
    # An APP segment before the frame header (EXIF, JFIF, ...) is skipped by its length.
    app = b"\xff\xe1" + (2 + 300).to_bytes(2, "big") + bytes(300)
    assert jpeg_size(data[:2] + app + data[2:]) == size
    assert read_jpeg_size(path) == size


def test_jpeg_size_refuses_what_has_no_frame_header():
    assert jpeg_size(b"not a jpeg at all") is None
    assert jpeg_size(b"\xff\xd8" + b"\x17" * 100 + b"\xff\xd9") is None
    assert jpeg_size(b"\xff\xd8\xff\xda\x00\x08" + bytes(6) + b"\xff\xd9") is None  # scan first
    assert jpeg_size(b"\xff\xd8\xff\xc0\x00\x11\x08") is None  # header cut short


def test_reduced_scale_is_the_smallest_exact_decode_that_covers():
    assert reduced_scale(1600, 900, 512, 288) == 2  # nuScenes -> 512x256: 800x450 covers, 400x225 not
    assert reduced_scale(1920, 1080, 512, 288) == 2  # nuPlan: 480x270 would not cover 288 rows
    assert reduced_scale(4096, 2048, 512, 256) == 8
    assert reduced_scale(3200, 1800, 512, 288) == 4
    assert reduced_scale(1601, 900, 512, 288) == 1  # 1601 / 2 is not a whole pixel grid
    assert reduced_scale(800, 450, 512, 288) == 1
    assert reduced_scale(482, 302, 512, 321) == 1  # upscaling: never reduce


@pytest.mark.parametrize("scale, flag", [(2, cv2.IMREAD_REDUCED_COLOR_2), (4, cv2.IMREAD_REDUCED_COLOR_4)])
def test_libjpeg_reduced_decode_is_a_full_decode_and_area_average(tmp_path, scale, flag):
    path = write_jpeg(tmp_path / "a.jpg", natural_texture(896, 1600))
    data = np.frombuffer(path.read_bytes(), np.uint8)
    reduced = cv2.imdecode(data, flag)
    area = cv2.resize(
        cv2.imdecode(data, cv2.IMREAD_COLOR), (1600 // scale, 896 // scale), interpolation=cv2.INTER_AREA
    )
    assert reduced.shape == area.shape
    assert psnr(reduced, area) >= FIRST_STAGE_MIN_PSNR_DB


def test_reduced_decode_matches_full_decode_and_resize_within_tolerance(tmp_path):
    rgb = natural_texture(900, 1600)
    path = write_jpeg(tmp_path / "a.jpg", rgb)
    full = resize_cover(read_jpeg(path), 512, 256)
    got = cover_jpeg(path, 512, 256, (1600, 900))
    assert got.shape == (256, 512, 3) and got.dtype == np.uint8
    diff = np.abs(got.astype(int) - full)
    assert 0 < diff.mean() <= MAX_MEAN_ABS  # not identical: the reduced path was taken
    assert psnr(got, full) >= MIN_PSNR_DB
    # What remains is the cost of resizing in two steps, not of the decode: a full decode resized
    # to the reduced size first and then to the target differs from the one-step resize as much.
    two_step = cv2.resize(read_jpeg(path), (800, 450), interpolation=cv2.INTER_AREA)
    two_step = resize_cover(two_step, 512, 256, full_size=(1600, 900))
    assert abs(psnr(got, full) - psnr(two_step, full)) < 1.0
    # Control: the tolerance separates the same picture from a picture one pixel off.
    shifted = resize_cover(read_jpeg(path)[:, 3:], 512, 256)
    assert psnr(shifted, full) < MIN_PSNR_DB


def test_without_a_reduction_the_cover_path_equals_the_full_path(tmp_path):
    path = write_jpeg(tmp_path / "a.jpg", natural_texture(450, 800))
    np.testing.assert_array_equal(cover_jpeg(path, 512, 256), resize_cover(read_jpeg(path), 512, 256))


def test_reduced_decode_keeps_the_pinhole_geometry(tmp_path):
    """A bright spot lands where the resized intrinsics put it, reduced decode or not."""
    W, H = 1600, 900
    K = np.array([[1266.0, 0, 816.3], [0, 1266.0, 491.5], [0, 0, 1]])
    yy, xx = np.mgrid[0:H, 0:W]
    spots = [(400.0, 300.0), (1203.0, 611.0), (816.3, 491.5)]
    img = np.full((H, W), 30.0)
    for u, v in spots:
        img += 220 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 6.0**2))
    rgb = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    path = write_jpeg(tmp_path / "spots.jpg", rgb, quality=95)
    K2 = resized_intrinsics(K, W, H, 512, 256)
    scale = K2[0, 0] / K[0, 0]
    out = cover_jpeg(path, 512, 256).astype(np.float64)[..., 1] - 30
    for u, v in spots:
        # where the source pixel centre (u, v) lands: u' = (u + 0.5) * scale - 0.5 - crop
        u2 = (u - K[0, 2]) * scale + K2[0, 2]
        v2 = (v - K[1, 2]) * scale + K2[1, 2]
        r0, c0 = int(round(v2)), int(round(u2))
        win = np.clip(out[r0 - 6 : r0 + 7, c0 - 6 : c0 + 7], 0, None)
        wy, wx = np.mgrid[r0 - 6 : r0 + 7, c0 - 6 : c0 + 7]
        assert abs((win * wx).sum() / win.sum() - u2) < 0.1
        assert abs((win * wy).sum() / win.sum() - v2) < 0.1


def test_size_mismatch_and_damage_name_the_file(tmp_path):
    path = write_jpeg(tmp_path / "a.jpg", natural_texture(900, 1600))
    with pytest.raises(DawnDataError, match="1600x900, the metadata says 1600x902") as e:
        cover_jpeg(path, 512, 256, (1600, 902))
    assert e.value.path == str(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DawnDataError, match="truncated"):
        cover_jpeg(path, 512, 256)
    path.write_bytes(b"\xff\xd8" + b"\x17" * 500 + b"\xff\xd9")
    with pytest.raises(DawnDataError, match="cannot be decoded"):
        cover_jpeg(path, 512, 256)
    with pytest.raises(DawnDataError, match="missing"):
        cover_jpeg(tmp_path / "gone.jpg", 512, 256)


def test_jpeg_image_pickles_and_the_converter_uses_its_cover(tmp_path):
    path = write_jpeg(tmp_path / "a.jpg", natural_texture(900, 1600))
    loader = pickle.loads(pickle.dumps(JpegImage(path, (1600, 900))))
    assert loader().shape == (900, 1600, 3)
    np.testing.assert_array_equal(cover_frame(loader, 512, 256), cover_jpeg(path, 512, 256))
    # A plain callable has no cover: the full image is resized.
    plain = lambda: read_jpeg(path)  # noqa: E731
    np.testing.assert_array_equal(cover_frame(plain, 512, 256), resize_cover(read_jpeg(path), 512, 256))
