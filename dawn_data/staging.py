"""Writing files and folders atomically: build a temporary sibling, rename it into place when complete.

Readers see either the old file (or folder) or the complete new one, never a half-written one, and
a failure leaves no temporary behind. Temporaries are hidden siblings named `.NAME.tmp` (or
`.STEM.tmp.SUFFIX` where a writer infers the format from the suffix), on the same file system as
the destination so that the final rename is atomic.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_sibling(path: Path, keep_suffix: bool = False) -> Path:
    """The hidden temporary beside `path` that an atomic write of it goes through."""
    path = Path(path)
    name = f".{path.stem}.tmp{path.suffix}" if keep_suffix else f".{path.name}.tmp"
    return path.with_name(name)


@contextmanager
def atomic_path(path: Path, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling of `path` to write; on success it replaces `path`, on failure it goes.

    `keep_suffix` keeps the destination's suffix last, for writers that choose the format by it
    (image and plot files).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


@contextmanager
def staged_folder(out: Path) -> Iterator[Path]:
    """Yield an empty temporary sibling of `out`; on success it replaces `out`, on failure it goes.

    Readers see either the old `out` or the complete new one, never a half-written folder.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
