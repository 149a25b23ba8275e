"""Shared fixtures (registered in conftest.py through `pytest_plugins`): small unified datasets built
through the command line from the synthetic corpus, once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from dawn_data.cli import app


def build_dataset(tmp: Path, source: str, logs: int, seconds: float, size: str = "128x64") -> Path:
    """synth SOURCE -> convert -> index (h4-f12-s1); returns the dataset folder."""
    runner = CliRunner()
    raw, data = tmp / f"raw-{source}", tmp / f"data-{source}"
    for args in (
        ["synth", source, "--out", str(raw), "--logs", str(logs), "--seconds", str(seconds), "--seed", "3"],
        ["convert", source, "--src", str(raw), "--out", str(data), "--size", size],
        ["index", str(data), "--history", "4", "--future", "12"],
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
    return data


@pytest.fixture(scope="session")
def small_navsim(tmp_path_factory) -> Path:
    """4 synthetic NAVSIM-format logs of 12 s (3 train, 1 test) at 128x64, indexed h4-f12-s1."""
    return build_dataset(tmp_path_factory.mktemp("small-navsim"), "navsim", logs=4, seconds=12)
