"""Parameter counts of a DAWN configuration, built on the meta device (no memory is allocated)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dawn_model.config import ModelConfig, PipelineConfig
from dawn_model.dawn import DAWN


@dataclass
class ModuleCount:
    name: str
    parameters: int
    note: str = ""


def count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def build_meta(cfg: ModelConfig) -> DAWN:
    """The model with every tensor on the meta device: shapes and counts only."""
    with torch.device("meta"):
        return DAWN(cfg)


def stage2_meta(model: DAWN) -> dict[str, nn.Module]:
    """The stage-2-only modules of a (meta) model: the resampler's decoder and the auxiliary planner."""
    if model.resampler is None:
        return {}
    from dawn_model.train.stage2 import ResamplerObjective

    with torch.device("meta"):
        return ResamplerObjective(model).stage_modules()


def parameter_counts(model: DAWN) -> list[ModuleCount]:
    """One row per module, then the inference and training totals."""
    cfg = model.cfg
    enc, res, pred, den = cfg.encoder, cfg.resampler, cfg.predictor, cfg.denoiser
    stage2 = stage2_meta(model)
    resampler_encoder = count(model.resampler)
    resampler_decoder = count(stage2.get("decoder"))
    aux = count(stage2.get("aux_denoiser")) + count(stage2.get("aux_head"))
    inference = count(model)
    return [
        ModuleCount(
            "encoder",
            count(model.encoder),
            f"ViT dim {enc.dim}, depth {enc.depth}, heads {enc.heads}, patch {enc.patch_size}, "
            f"tubelet {enc.tubelet_size}, {enc.num_tokens} tokens",
        ),
        ModuleCount(
            "resampler (encoder part)",
            resampler_encoder,
            f"{res.num_latents} latents, dim {res.dim}, heads {res.heads}, {res.encoder_layers} layers",
        ),
        ModuleCount("resampler (decoder, stage 2 only)", resampler_decoder, f"{res.decoder_layers} layers"),
        ModuleCount("conditioning", count(model.conditioning), "ego status + driving command tokens"),
        ModuleCount(
            "world predictor",
            count(model.predictor),
            f"dim {pred.dim}, depth {pred.depth}, heads {pred.heads}",
        ),
        ModuleCount(
            "action denoiser",
            count(model.denoiser),
            f"DiT dim {den.dim}, depth {den.depth}, heads {den.heads}, {den.modes} modes",
        ),
        ModuleCount("action head", count(model.action_head), "(x, y, yaw) per pose + mode score"),
        ModuleCount("aux planner (stage 2 only)", aux, "denoiser + head reading the context z only"),
        ModuleCount(
            "total at inference", inference, "encoder, resampler encoder, conditioning, predictor, planner"
        ),
        ModuleCount("total (all modules)", inference + resampler_decoder + aux),
        ModuleCount(
            "EMA teacher (training only)",
            count(model.encoder) + count(model.resampler),
            "copy of encoder + resampler, updated by EMA, not by gradient",
        ),
    ]


def human(n: int) -> str:
    if n >= 1e9:
        return f"{n / 1e9:.2f}B"
    if n >= 1e6:
        return f"{n / 1e6:.2f}M"
    if n >= 1e3:
        return f"{n / 1e3:.1f}K"
    return str(n)


def format_counts(pipeline: PipelineConfig, rows: list[ModuleCount]) -> str:
    """Markdown table of the counts."""
    lines = [
        f"pipeline: {pipeline.name}" + (f" - {pipeline.description}" if pipeline.description else ""),
        "",
        "| module | parameters | exact | configuration |",
        "|---|---:|---:|---|",
    ]
    for r in rows:
        lines.append(f"| {r.name} | {human(r.parameters)} | {r.parameters:,} | {r.note} |")
    return "\n".join(lines)
