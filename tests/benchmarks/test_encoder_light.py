"""The encoder light benchmark: raw-patch tokens in the encoder's order and its stage-1 variants."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dawn_model.config import load_pipeline
from dawn_model.train.masks import sample_masks
from tests.fixtures.benchmark_scripts import load_benchmark

bench = load_benchmark("encoder_light")


def test_raw_patches_are_row_major_patches_of_the_frame() -> None:
    frames = np.arange(2 * 3 * 8 * 16, dtype=np.uint8).reshape(2, 3, 8, 16)
    tokens = bench.raw_patches(frames, 4)  # a 2 x 4 grid of 4-px patches
    assert tokens.shape == (2, 8, 3 * 16)
    # token 5 = grid row 1, column 1: pixels rows 4..7, columns 4..7, channel-major
    expected = frames[1, :, 4:8, 4:8].astype(np.float32).reshape(-1) / 255.0
    np.testing.assert_allclose(tokens[1, 5], expected)


def test_the_whole_slice_generator_masks_one_time_slice_of_the_grid() -> None:
    spec = bench.MASKS["vjepa2 + whole slice"][-1]
    grid = (2, 8, 16)
    masks = sample_masks(spec, grid, 16, np.random.default_rng(0))
    per_slice = 8 * 16
    for target in masks.target:
        # every target is one full slice: tokens 0..127 or 128..255
        assert sorted(target.tolist()) in (list(range(per_slice)), list(range(per_slice, 2 * per_slice)))


@pytest.mark.parametrize("name", list(bench.VARIANTS))
def test_each_variant_changes_only_what_it_names(name: str) -> None:
    base = load_pipeline("pipelines/demo.toml")
    v = bench.VARIANTS[name]
    cfg = bench.variant_pipeline(base, v)
    assert cfg.model.encoder.patch_size == v.patch
    assert cfg.model.encoder.dim == (v.dim or base.model.encoder.dim)
    assert cfg.model.encoder.tubelet_size == (v.tubelet or base.model.encoder.tubelet_size)
    assert cfg.stage1.epochs == v.epochs
    assert cfg.stage1.pixel_weight == v.pixel
    assert cfg.model.resampler == base.model.resampler and cfg.stage2 == base.stage2
    assert v.masks in bench.MASKS


def test_only_a_finished_cache_counts_as_done(tmp_path) -> None:
    cache = tmp_path / "cache"
    assert not bench.cache_complete(cache)
    cache.mkdir()
    (cache / "manifest.json").write_text(json.dumps({"complete": False}))
    assert not bench.cache_complete(cache)  # interrupted: built again
    (cache / "manifest.json").write_text(json.dumps({"complete": True}))
    assert bench.cache_complete(cache)


def test_named_runs_parse_and_refuse_malformed_ones() -> None:
    assert bench.named_runs(["demo=demo_out/runs/stage2", "p8=/x/y"]) == {
        "demo": Path("demo_out/runs/stage2"),
        "p8": Path("/x/y"),
    }
    for bad in (["demo"], ["=runs/x"], ["demo="], ["a/b=runs/x"], ["a=x", "a=y"]):
        with pytest.raises(ValueError):
            bench.named_runs(bad)
