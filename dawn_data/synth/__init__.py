"""Synthetic corpora: one procedural world (world.py, render.py) written in each source's format."""

from __future__ import annotations

import importlib
from collections.abc import Callable

# format name -> "module:function"; the function signature is
#   write(out: Path, logs: int, seconds: float, seed: int, *, scenarios: str, workers: int,
#         progress: Callable[[int, int], None] | None, **format_options) -> None
WRITERS: dict[str, str] = {
    "nuscenes": "dawn_data.synth.nuscenes_format:write",
    "navsim": "dawn_data.synth.navsim_format:write",
    "covla": "dawn_data.synth.covla_format:write",
    "drivingdojo": "dawn_data.synth.drivingdojo_format:write",
    "mcap": "dawn_data.synth.mcap_format:write",
}


def get_writer(name: str) -> Callable[..., None]:
    if name not in WRITERS:
        raise KeyError(f"unknown synthetic format {name!r}; known: {', '.join(sorted(WRITERS))}")
    module, _, attr = WRITERS[name].partition(":")
    return getattr(importlib.import_module(module), attr)
