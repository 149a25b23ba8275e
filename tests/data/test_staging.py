"""Atomic writes: a destination is either the old file or the complete new one, never half-written."""

from __future__ import annotations

import pytest

from dawn_data.staging import atomic_path, staged_folder, temporary_sibling, write_text_atomic


def test_atomic_path_replaces_on_success_and_leaves_the_old_file_on_failure(tmp_path):
    path = tmp_path / "sub" / "out.json"
    write_text_atomic(path, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert path.read_text() == "old"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.json"]
    with atomic_path(path) as tmp:
        assert tmp == temporary_sibling(path) == path.with_name(".out.json.tmp")
        tmp.write_text("new")
        assert path.read_text() == "old"  # readers see the old file until the rename
    assert path.read_text() == "new" and not tmp.exists()


def test_keep_suffix_names_the_temporary_by_the_destination_format(tmp_path):
    assert temporary_sibling(tmp_path / "plot.png", keep_suffix=True).name == ".plot.tmp.png"


def test_staged_folder_replaces_a_folder_whole(tmp_path):
    out = tmp_path / "corpus"
    with staged_folder(out) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(ValueError):
        with staged_folder(out) as tmp:
            (tmp / "b").write_text("2")
            raise ValueError
    assert sorted(p.name for p in out.iterdir()) == ["a"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["corpus"]
