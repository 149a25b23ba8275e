"""The contract every registered source keeps: its options, refused when unknown."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from dawn_data.errors import DawnDataError
from dawn_data.sources import SOURCES, get_source
from dawn_data.sources.mcap import McapOptions


def _declared(cls) -> tuple[str, ...]:
    """The keyword options a source's constructor takes by name (MCAP: its options dataclass)."""
    if cls.name == "mcap":
        return tuple(f.name for f in dataclasses.fields(McapOptions))
    params = inspect.signature(cls.__init__).parameters.values()
    return tuple(p.name for p in params if p.kind == p.KEYWORD_ONLY or p.kind == p.POSITIONAL_OR_KEYWORD)[2:]


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_every_source_lists_the_options_it_takes_and_refuses_others(name, tmp_path):
    cls = get_source(name)
    assert cls.name == name
    assert set(cls.OPTIONS) == set(_declared(cls)) and cls.OPTIONS
    with pytest.raises(DawnDataError) as e:
        cls(tmp_path, no_such_option="1", another="2")
    message = str(e.value)
    assert "unknown" in message and "another, no_such_option" in message
    for option in cls.OPTIONS:  # the refusal names what is accepted
        assert option in message
