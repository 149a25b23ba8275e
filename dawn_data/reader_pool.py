"""Open video readers for data loading: a bounded pool per process, and DataLoader workers that fork safely.

Every reader of clips (`WindowDataset`, training, the latent cache, evaluation, the NAVSIM submission)
keeps its open `VideoReader`s in a `ReaderPool`, one per log at most, the least recently used closed past
`max_open`, and reads a clip's consecutive frames in one seek + forward decode (`read_frames`).

Decoder state must never cross a fork (`dawn_data.forking`). `ProcessReaders` opens its pool lazily in
the process that reads (the DataLoader worker, never the parent) and pickles without it;
`fork_safe_iter` and `fork_safe_worker_init` take care of what the parent may still hold when its
workers fork. Nothing here imports torch.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dawn_data.forking import fork_guard, park, park_inherited_video_state
from dawn_data.video import VideoReader, set_decode_threads


class ReaderPool:
    """Open VideoReaders by path, at most ``max_open`` at a time (least recently used closed first)."""

    def __init__(self, max_open: int = 32) -> None:
        self.max_open = max_open
        self._readers: OrderedDict[Path, VideoReader] = OrderedDict()

    def get(self, path: Path) -> VideoReader:
        reader = self._readers.pop(path, None)
        if reader is None:
            reader = VideoReader(path)
            while len(self._readers) >= self.max_open:
                _, old = self._readers.popitem(last=False)
                old.close()
        self._readers[path] = reader
        return reader

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()

    def __len__(self) -> int:
        return len(self._readers)


def read_frames(pool: ReaderPool, path: Path, first: int, last: int) -> np.ndarray:
    """Frames ``first..last`` (inclusive) of one video in one forward pass: (n, H, W, 3) uint8."""
    return pool.get(path).read(list(range(first, last + 1)))


class ProcessReaders:
    """The `ReaderPool` of the process that reads: created on first use in each process, left behind
    (neither used nor closed) by a forked child, never pickled."""

    def __init__(self, max_open: int = 32) -> None:
        self.max_open = max_open
        self._pool: ReaderPool | None = None
        self._pool_pid: int | None = None

    @property
    def pool(self) -> ReaderPool:
        if self._pool is not None and self._pool_pid != os.getpid():
            # inherited through fork: its decoders' threads stayed in the parent, so the readers can be
            # neither used nor closed here; they are parked and this process opens its own
            park(self._pool)
            self._pool = None
        if self._pool is None:
            self._pool = ReaderPool(self.max_open)
            self._pool_pid = os.getpid()
        return self._pool

    def read(self, path: Path, frames: list[int]) -> np.ndarray:
        """Frames of one video (frame indices, ascending) -> (n, H, W, 3) uint8."""
        return self.pool.get(path).read(frames)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_pool"] = None  # open decoders never travel to another process
        return state


def fork_safe_iter(loader: Any) -> Iterator:
    """``iter(loader)`` (a torch DataLoader), its workers forked under `dawn_data.forking.fork_guard`:
    none inherits a collectable decoder it could free."""
    if not loader.num_workers:
        return iter(loader)
    with fork_guard():
        return iter(loader)


def fork_safe_worker_init(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: set aside the video scaler a forked worker inherits from its parent
    (a cache built in the same process, a test that read a video; `dawn_data.forking`), and decode on
    one thread: the workers share the cores with each other and with the process they feed, and a
    clip is a few frames after a seek, where a decoder's frame threads mostly wait to fill."""
    park_inherited_video_state()
    set_decode_threads(1)
