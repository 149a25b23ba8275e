"""Stage 1's pixel term: targets in the encoder's token order, the objective's total, its gradient path,
the pipeline key and the decoder's place in the checkpoint."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from torch import nn

from dawn_data.errors import DawnDataError
from dawn_model.config import load_pipeline
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.jepa_predictor import JepaPredictor, predictor_config_for
from dawn_model.train.masks import VJEPA2_MASKS, multiblock_masks
from dawn_model.train.stage1 import JepaObjective, PixelDecoder, Stage1Task, tubelet_pixels
from tests.fixtures.model_support import tiny_model
from tests.fixtures.training import TINY, tiny_pipeline_text, train_stage


def test_tubelet_pixels_are_each_tokens_own_pixels_in_the_encoders_order() -> None:
    t, p = 2, 4
    video = torch.randn(2, 3, 4, 8, 12)
    # a patch embedding whose output channel o copies input (c, t, h, w) number o: each token's raw pixels
    embed = nn.Conv3d(3, 3 * t * p * p, kernel_size=(t, p, p), stride=(t, p, p), bias=False)
    with torch.no_grad():
        embed.weight.copy_(torch.eye(3 * t * p * p).reshape(3 * t * p * p, 3, t, p, p))
    raw = embed(video).flatten(2).transpose(1, 2)  # (B, N, pixels): the encoder's token order
    raw = (raw - raw.mean(-1, keepdim=True)) / (raw.var(-1, keepdim=True) + 1e-6) ** 0.5
    out = tubelet_pixels(video, t, p)
    assert out.shape == (2, 2 * 2 * 3, 3 * t * p * p)
    assert torch.allclose(out, raw, atol=1e-5)
    assert torch.allclose(out.mean(-1), torch.zeros(2, 12), atol=1e-5)
    assert torch.allclose(out.var(-1), torch.ones(2, 12), atol=1e-3)


def _objective(pixel_weight: float) -> tuple[JepaObjective, dict]:
    model = tiny_model(perturb=False)
    enc = model.encoder
    torch.manual_seed(0)
    predictor = JepaPredictor(predictor_config_for(enc.cfg, len(VJEPA2_MASKS)), enc.cfg.dim)
    e = enc.cfg
    decoder = PixelDecoder(e.dim, 3 * e.tubelet_size * e.patch_size**2) if pixel_weight else None
    video = torch.randn(2, 3, e.frames, e.img_height, e.img_width)
    grid = enc.grid_of(video.shape)
    sets = multiblock_masks(VJEPA2_MASKS, grid, 2, np.random.default_rng(0))
    contexts = [torch.from_numpy(s.context) for s in sets]
    targets = [torch.from_numpy(s.target) for s in sets]
    feats = [torch.randn(2, t.shape[1], e.dim) for t in targets]
    objective = JepaObjective(enc, predictor, decoder, pixel_weight)
    return objective, {"video": video, "contexts": contexts, "targets": targets, "teacher_features": feats}


def test_the_pixel_term_adds_its_weight_to_the_total_and_trains_the_encoder() -> None:
    objective, batch = _objective(0.5)
    out = objective(**batch)
    assert set(out) >= {"jepa", "pixel", "total"}
    assert out["pixel"].item() > 0.1  # an untrained decoder is far from the normalised pixels
    assert torch.allclose(out["total"], out["jepa"] + 0.5 * out["pixel"])
    out["pixel"].backward()
    patch = objective.encoder.patch_embed.proj.weight.grad
    assert patch is not None and patch.abs().max() > 0
    assert all(p.grad is None for p in objective.predictor.parameters())  # the pixel term skips it
    plain, batch = _objective(0.0)
    out = plain(**batch)
    assert "pixel" not in out and torch.equal(out["total"], out["jepa"])


def test_pixel_weight_is_a_stage1_key_only(tmp_path) -> None:
    assert load_pipeline(TINY).stage1.pixel_weight == 0.0  # the seed's objective unless asked
    text = tiny_pipeline_text().replace("[stage1]\n", "[stage1]\npixel_weight = 0.25\n")
    (tmp_path / "p.toml").write_text(text)
    assert load_pipeline(tmp_path / "p.toml").stage1.pixel_weight == 0.25
    (tmp_path / "neg.toml").write_text(text.replace("0.25", "-1.0"))
    with pytest.raises(DawnDataError, match="pixel_weight"):
        load_pipeline(tmp_path / "neg.toml")
    stage2 = tiny_pipeline_text().replace("[stage2]\n", "[stage2]\npixel_weight = 1.0\n")
    (tmp_path / "s2.toml").write_text(stage2)
    with pytest.raises(DawnDataError, match="unknown key 'pixel_weight'"):
        load_pipeline(tmp_path / "s2.toml")


def test_a_stage1_run_with_pixels_logs_the_term_and_keeps_the_decoder(tmp_path, synth_dataset) -> None:
    base = load_pipeline(TINY)
    pipeline = dataclasses.replace(base, stage1=dataclasses.replace(base.stage1, pixel_weight=1.0))
    run = train_stage(1, tmp_path / "run", pipeline=pipeline, data=synth_dataset, max_steps=3)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(r["pixel"] > 0 for r in rows)
    last = ckpt.latest_checkpoint(run)  # what a resumed run reads: the stage's extra modules with it
    extra = ckpt.read_tensors(last, ckpt.EXTRA_FILE)
    saved = {k: v for k, v in extra.items() if k.startswith("pixel_decoder.")}
    assert saved and any(k.startswith("jepa_predictor.") for k in extra)
    task = Stage1Task(pipeline, data=synth_dataset, split="all", num_workers=0)
    assert not torch.equal(task.pixel_decoder.mlp.fc2.weight, saved["pixel_decoder.mlp.fc2.weight"])
    task.load_state(ckpt.read_tensors(last, ckpt.TEACHER_FILE), extra)
    assert torch.equal(task.pixel_decoder.mlp.fc2.weight, saved["pixel_decoder.mlp.fc2.weight"])
