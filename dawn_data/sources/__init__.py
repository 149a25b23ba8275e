"""Registry of corpora. Adding one = one module implementing `Source` + one line here."""

from __future__ import annotations

import importlib

from dawn_data.sources.base import Source

SOURCES: dict[str, str] = {
    "nuscenes": "dawn_data.sources.nuscenes:NuScenesSource",
    "navsim": "dawn_data.sources.navsim:NavsimSource",
    "covla": "dawn_data.sources.covla:CovlaSource",
    "drivingdojo": "dawn_data.sources.drivingdojo:DrivingDojoSource",
    "mcap": "dawn_data.sources.mcap.source:McapSource",
}


def get_source(name: str) -> type[Source]:
    """The Source class registered under `name` (imported on demand)."""
    if name not in SOURCES:
        raise KeyError(f"unknown source {name!r}; known: {', '.join(sorted(SOURCES))}")
    return import_source(SOURCES[name])


def import_source(spec: str) -> type[Source]:
    """The Source class at "module:attr"."""
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)
