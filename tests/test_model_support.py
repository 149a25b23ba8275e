"""Shared helpers of the model tests: a tiny DAWN configuration and random inputs (no tests here)."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch

from dawn_model.config import ModelConfig, pipeline_from_dict
from dawn_model.dawn import DAWN

TINY: dict[str, Any] = {
    "data": {"history": 4, "future": 6, "fps": 2.0, "width": 64, "height": 32, "poses": 4},
    "model": {
        "encoder": {"patch_size": 16, "tubelet_size": 2, "dim": 32, "depth": 1, "heads": 2},
        "resampler": {
            "num_latents": 4,
            "dim": 32,
            "heads": 2,
            "encoder_layers": 1,
            "decoder_layers": 1,
            "latent_dim": 24,
        },
        "predictor": {"dim": 32, "depth": 2, "heads": 2, "checkpointing": False},
        "denoiser": {"dim": 32, "depth": 2, "heads": 2, "modes": 3},
        "interaction": {"rounds": 3, "horizon_s": 1.5, "train_rounds": 2},
        "trajectory": {"mean": [2.0, 0.0, 0.0], "std": [2.0, 1.0, 0.2]},
    },
}


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run torch single-threaded: the tiny test models are bound by per-operation overhead, and spinning
    intra-op threads on a shared machine make them many times slower, not faster."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def tiny_config(**sections: dict[str, Any]) -> ModelConfig:
    """The tiny model configuration, with ``section={key: value}`` overrides of [model.section]."""
    raw = copy.deepcopy(TINY)
    for name, values in sections.items():
        raw["model"].setdefault(name, {}).update(values)
    return pipeline_from_dict(raw).model


def tiny_model(seed: int = 0, perturb: bool = True, **sections: dict[str, Any]) -> DAWN:
    """A tiny DAWN in eval mode. ``perturb`` moves every weight off its initial value, so zero-initialised
    gates are open and every input really reaches the output (an untrained adaLN-Zero net ignores them)."""
    torch.manual_seed(seed)
    model = DAWN(tiny_config(**sections)).eval()
    if perturb:
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.1)
    return model


def inputs(model: DAWN, batch: int = 2, seed: int = 1) -> dict[str, torch.Tensor]:
    """Random video, ego status, command, trajectory and target latents of the model's shapes."""
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    enc = cfg.encoder
    steps = cfg.predictor.target_frames
    return {
        "video": torch.randn(batch, 3, enc.frames, enc.img_height, enc.img_width, generator=g),
        "ego_status": torch.randn(batch, cfg.conditioning.num_inputs, generator=g),
        "command": torch.randint(0, cfg.conditioning.commands, (batch,), generator=g),
        "trajectory": torch.randn(batch, cfg.trajectory.poses, 3, generator=g) * 2,
        "z_target": torch.randn(
            batch, steps, cfg.resampler.num_latents, cfg.resampler.latent_dim, generator=g
        ),
    }
