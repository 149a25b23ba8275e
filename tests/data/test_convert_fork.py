"""Conversion workers fork on Linux, when the pool is made: before this conversion decodes anything,
and safely after earlier video work in the same process."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import dawn_data.forking
from dawn_data import convert as conv

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers fork on Linux only")


def _mark() -> object:
    """In a worker: the mark its parent had set when the worker started (None if it had not)."""
    return getattr(dawn_data.forking, "_test_mark", None)


@linux_only
def test_workers_fork_when_the_pool_is_made(monkeypatch) -> None:
    assert conv._pool_context().get_start_method() == "fork"
    monkeypatch.setattr(dawn_data.forking, "_test_mark", "before", raising=False)
    pool = conv._start_pool(2)
    try:
        # set after the pool was made: a worker that forked later (at its first real task) would see it
        monkeypatch.setattr(dawn_data.forking, "_test_mark", "after", raising=False)
        marks = {pool.submit(_mark).result(timeout=60) for _ in range(8)}
    finally:
        pool.shutdown()
    assert marks == {"before"}


@linux_only
def test_two_workers_after_video_work_in_this_process(tmp_path: Path) -> None:
    """A process that decoded video with threaded decoders, dropped the readers unclosed (garbage in
    reference cycles) and converted colours with a threaded scaler, then converts with two workers:
    it finishes, with the bytes of one worker. Run in a child with a deadline, so a hang fails."""
    script = textwrap.dedent(
        f"""
        import hashlib
        from pathlib import Path
        import av
        import numpy as np
        from dawn_data.convert import ConvertOptions, convert
        from dawn_data.synth import get_writer
        from dawn_data.video import VideoReader, write_video

        tmp = Path({str(tmp_path)!r})
        get_writer("navsim")(tmp / "raw", logs=3, seconds=4.0, seed=1)
        frames = [np.random.default_rng(i).integers(0, 255, (128, 256, 3), dtype=np.uint8) for i in range(12)]
        write_video(tmp / "v.mp4", frames, 2.0)
        readers = [VideoReader(tmp / "v.mp4") for _ in range(3)]
        for r in readers:
            r.read([0, 5, 11])
        del readers, r
        picture = av.VideoFrame.from_ndarray(frames[0], format="rgb24")
        picture.reformat(width=128, height=64, format="yuv420p", threads=0).to_ndarray(threads=0)

        def digest(root):
            return {{str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                     for p in sorted(root.rglob("*")) if p.is_file() and p.name != "info.json"}}

        options = ConvertOptions(width=256, height=128)
        two = convert("navsim", tmp / "raw", tmp / "two", options=options, workers=2)
        one = convert("navsim", tmp / "raw", tmp / "one", options=options, workers=1)
        assert two.frames == one.frames > 0
        assert digest(tmp / "two") == digest(tmp / "one")
        print("same", two.frames)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=Path.cwd()
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[0] == "same" and int(out.stdout.split()[1]) > 0


def _decoder_threads(path: str) -> int:
    """The thread count a decoder opened here now gets."""
    import av

    from dawn_data.video import threaded_decoding

    with av.open(path) as container:
        stream = container.streams.video[0]
        threaded_decoding(stream)
        return stream.thread_count


@linux_only
def test_parallel_conversion_decodes_on_one_thread_per_process(tmp_path: Path) -> None:
    """Workers, and this process while it converts beside them, open decoders of one thread each (the
    processes share the cores); alone, this process's decoders take the codec's own thread count."""
    import numpy as np

    from dawn_data.video import write_video

    video = tmp_path / "v.mp4"
    write_video(video, [np.zeros((64, 64, 3), dtype=np.uint8)] * 4, 2.0)
    alone = _decoder_threads(str(video))
    assert alone == 0  # the codec's choice: a thread per core
    pool = conv._start_pool(1)
    try:
        assert pool.submit(_decoder_threads, str(video)).result(timeout=60) == 1
    finally:
        pool.shutdown()
    beside: list[int] = []

    def task(log: str) -> None:
        beside.append(_decoder_threads(str(video)))  # runs here, while the pool's worker is up
        return None

    conv._run_parallel(2, ["a", "b"], task, lambda result: None)
    assert beside == [1, 1]
    assert _decoder_threads(str(video)) == alone
