"""Forking a process that may have decoded or encoded video: what its children must not touch.

PyAV's decoders and scalers run threads, and a forked child has none of its parent's threads. A
decoder or scaler the child inherits can therefore be neither used nor freed there: either waits
forever on threads that do not exist. Two routes lead a child to one:

- garbage: PyAV containers sit in reference cycles, so a closed or dropped reader waits for the
  parent's cycle collector. Forked before that, a child inherits it as garbage and its own collector
  frees it. `fork_guard` collects first and freezes what remains (out of the collector's reach)
  while the children fork, and thaws it in the parent afterwards;
- PyAV's per-thread scaler: the parent's last frame conversion leaves one behind, which the child's
  first conversion would reuse. `park_inherited_video_state`, run first in the child, sets it aside.

What is set aside is kept alive here, never used and never freed. Both the DataLoader workers of
`dawn_data.reader_pool` and the conversion workers of `dawn_data.convert` fork this way.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

# decoder state a forked process inherited and must keep alive without touching
_INHERITED: list[object] = []


def park(obj: object) -> None:
    """Keep an inherited object alive, unused: freeing it in a forked child would hang."""
    _INHERITED.append(obj)


@contextmanager
def fork_guard() -> Iterator[None]:
    """Fork children inside this block: no collectable decoder is left for them to free."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def park_inherited_video_state() -> None:
    """In a forked child, before any video work: set aside the PyAV scaler inherited from the parent."""
    try:
        from av.video import frame as av_frame
    except ImportError:  # pragma: no cover - PyAV is a dependency
        return
    local = getattr(av_frame, "_thread_local", None)
    inherited = getattr(local, "reformatter", None)
    if inherited is not None:
        park(inherited)
        local.reformatter = None
