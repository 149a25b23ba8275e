"""A conversion killed with SIGKILL and resumed yields the same bytes as an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dawn_data.synth import get_writer
from dawn_data.writer import staging_dir

CLI = [sys.executable, "-c", "from dawn_data.cli import main; main()"]


def _files(root: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_file() and rel != "meta/info.json":
            out[rel] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, dict[str, bytes]]:
    root = tmp_path_factory.mktemp("kill")
    src = root / "navsim"
    # the logs after the first must take well over the longest kill delay (0.15 s) to convert: 8 s
    # logs (16 frames) were converted and published within it on a fast machine; 40 s logs take
    # about 0.2 s each at 256x128
    get_writer("navsim")(src, logs=4, seconds=40.0, seed=5)
    ref = root / "reference"
    subprocess.run(
        [*CLI, "convert", "navsim", "--src", src, "--out", ref, "--size", "256x128"],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return src, _files(ref)


def _kill_when(cmd: list, out: Path, done_markers: int, extra_delay: float) -> bool:
    """Start the conversion, SIGKILL it once `done_markers` logs are finished (+ a delay)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    parts = staging_dir(out) / "parts"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if parts.exists() and len(list(parts.glob("*.done"))) >= done_markers:
            time.sleep(extra_delay)
            break
        time.sleep(0.005)
    killed = proc.poll() is None
    if killed:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    return killed


@pytest.mark.parametrize("done_markers,delay", [(0, 0.0), (1, 0.0), (1, 0.15), (3, 0.05)])
def test_sigkill_then_resume_is_byte_identical(corpus, tmp_path, done_markers, delay):
    src, reference = corpus
    out = tmp_path / "ds"
    cmd = [*CLI, "convert", "navsim", "--src", src, "--out", out, "--size", "256x128"]
    assert _kill_when(cmd, out, done_markers, delay), "the conversion finished before it could be killed"
    assert not out.exists() and staging_dir(out).exists()
    subprocess.run([*cmd, "--resume"], check=True, capture_output=True, timeout=300)
    assert not staging_dir(out).exists()
    got = _files(out)
    assert sorted(got) == sorted(reference)
    for rel, data in reference.items():
        assert got[rel] == data, rel
