"""Synthetic corpora written with several processes: the same bytes as with one, progress per log."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dawn_data.synth import WRITERS, get_writer


def _digest(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under root."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.parametrize("source", sorted(WRITERS))
def test_two_workers_write_the_same_files_as_one(source, tmp_path):
    writer = get_writer(source)
    calls: list[tuple[int, int]] = []
    # three logs of three families (stop lines and crossings are drawn from a per-log cache)
    writer(tmp_path / "one", logs=3, seconds=3.0, seed=5, scenarios="all")
    writer(
        tmp_path / "two",
        logs=3,
        seconds=3.0,
        seed=5,
        scenarios="all",
        workers=2,
        progress=lambda done, total: calls.append((done, total)),
    )
    one, two = _digest(tmp_path / "one"), _digest(tmp_path / "two")
    assert len(one) >= 3 and one == two
    assert calls == [(1, 3), (2, 3), (3, 3)]


def test_a_failing_log_fails_the_corpus_and_leaves_nothing(tmp_path, monkeypatch):
    from dawn_data.synth import navsim_format

    def broken(log, frames, rig, blobs):
        raise RuntimeError(f"cannot render {log.name}")

    monkeypatch.setattr(navsim_format, "write_images", broken)
    with pytest.raises(RuntimeError, match="cannot render"):
        navsim_format.write(tmp_path / "c", logs=2, seconds=2.0, seed=0)
    assert not any(tmp_path.iterdir())


def test_cli_workers_option(tmp_path):
    from dawn_data.cli import app

    args = ["synth", "drivingdojo", "--logs", "2", "--seconds", "2", "--seed", "1"]
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "a"), "--workers", "2"])
    assert result.exit_code == 0, result.output
    get_writer("drivingdojo")(tmp_path / "b", logs=2, seconds=2.0, seed=1)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "c"), "-O", "workers=2"])
    assert result.exit_code != 0 and "no option" in result.output
