import numpy as np
import pytest

from dawn_data.errors import DawnDataError
from dawn_data.video import VideoReader, VideoWriter, set_decode_threads, write_video
from tests.fixtures.pattern_source import pattern_image


def _write(path, n, **kw):
    return write_video(path, (pattern_image(k, 256, 512) for k in range(n)), fps=2, **kw)


def _nearest(frame, n):
    errs = [np.abs(frame.astype(int) - pattern_image(k, 256, 512)).mean() for k in range(n)]
    return int(np.argmin(errs)), min(errs)


def test_random_access_is_frame_exact(tmp_path):
    path = tmp_path / "v.mp4"
    n = 50
    assert _write(path, n) == n
    rng = np.random.default_rng(0)
    indices = [0, n - 1, 25, 24, 26, 7, 7, 49, 1] + rng.integers(0, n, 20).tolist()
    with VideoReader(path) as r:
        assert len(r) == n and r.count_frames() == n
        frames = r.read(indices)
    assert frames.shape == (len(indices), 256, 512, 3) and frames.dtype == np.uint8
    for k, frame in zip(indices, frames):
        best, err = _nearest(frame, n)
        assert best == k, f"asked frame {k}, decoded frame {best}"
        assert err < 4.0  # lossy codec, but visually the same frame


def test_sequential_iteration_matches_random_access(tmp_path):
    path = tmp_path / "v.mp4"
    _write(path, 20)
    with VideoReader(path) as r:
        seq = np.stack(list(r.iter_frames()))
        rand = r.read(list(range(19, -1, -1)))
    assert seq.shape[0] == 20
    np.testing.assert_array_equal(seq, rand[::-1])


def test_same_frames_give_identical_bytes(tmp_path):
    a, b = tmp_path / "a.mp4", tmp_path / "b.mp4"
    _write(a, 12)
    _write(b, 12)
    assert a.read_bytes() == b.read_bytes()


def test_failed_write_leaves_no_file(tmp_path):
    path = tmp_path / "v.mp4"
    with pytest.raises(RuntimeError):
        with VideoWriter(path, 2, 512, 256) as w:
            w.write(pattern_image(0, 256, 512))
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_out_of_range_and_missing(tmp_path):
    path = tmp_path / "v.mp4"
    _write(path, 5)
    with VideoReader(path) as r, pytest.raises(DawnDataError, match="out of range"):
        r.read([5])
    with pytest.raises(DawnDataError, match="does not exist"):
        VideoReader(tmp_path / "nope.mp4")
    (tmp_path / "zero.mp4").write_bytes(b"")
    with pytest.raises(DawnDataError, match="zero.mp4"):
        VideoReader(tmp_path / "zero.mp4")


def test_decoder_threads_apply_to_readers_opened_after(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, [np.zeros((32, 32, 3), dtype=np.uint8)] * 3, 2.0)
    previous = set_decode_threads(1)
    try:
        with VideoReader(path) as one:
            assert one._stream.thread_count == 1
            assert set_decode_threads(0) == 1  # the count it replaces
            with VideoReader(path) as auto:
                assert auto._stream.thread_count == 0  # the codec's choice
            assert one._stream.thread_count == 1  # an open reader keeps what it was opened with
            frames = one.read([0, 2])
            assert frames.shape == (2, 32, 32, 3)
        with pytest.raises(ValueError, match="decoder threads must be >= 0"):
            set_decode_threads(-1)
    finally:
        set_decode_threads(previous)
