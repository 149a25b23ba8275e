"""Pretrained V-JEPA 2 weights as the start of training (``--init-encoder``).

A source is one of
* a Hugging Face ``VJEPA2Model`` folder (``config.json`` + weights): student and EMA teacher both start
  from its encoder;
* an official V-JEPA 2 checkpoint (``.pt``): the student starts from its ``encoder`` and the teacher from
  its ``target_encoder`` (either one alone serves both);
* a Hugging Face Hub id (``facebook/vjepa2-vitl-fpc64-256``), fetched with ``huggingface_hub`` into its
  local cache when the network allows, then read as a folder.

The architecture of the weights must be the pipeline's ``[model.encoder]``; the input geometry (image size,
frames) is the pipeline's, since RoPE weights do not depend on it. ``pretrained_checkpoint`` writes a
"stage 0" checkpoint (the pipeline's DAWN with the pretrained encoder and its teacher) so that the encoder-
level cache and stage 2 can start from it when stage 1 is skipped.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from dawn_data.errors import DawnDataError
from dawn_model.config import PipelineConfig, to_dict
from dawn_model.modules.encoder import EncoderConfig, VJEPA2Encoder
from dawn_model.train import checkpoint as ckpt
from dawn_model.weights import (
    GEOMETRY_FIELDS,
    encoder_config_from_hf,
    hf_to_encoder_state_dict,
    load_encoder_weights,
    read_hf_state_dict,
    read_official_state_dict,
)

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


@dataclass
class PretrainedEncoder:
    """Student and teacher encoder state dicts (our key names) and where they came from."""

    student: dict[str, Tensor]
    teacher: dict[str, Tensor]
    source: dict[str, Any]


def _arch(cfg: EncoderConfig) -> dict[str, Any]:
    return {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in GEOMETRY_FIELDS}


def _check_arch(found: EncoderConfig, wanted: EncoderConfig, where: str | Path) -> None:
    a, b = _arch(found), _arch(wanted)
    diffs = [f"{k} {a[k]!r} (pipeline: {b[k]!r})" for k in a if a[k] != b[k]]
    if diffs:
        raise DawnDataError(
            where, "V-JEPA 2 weights do not fit the pipeline's [model.encoder]: " + ", ".join(diffs)
        )


def resolve_source(source: str | Path) -> Path:
    """A local path as it is; a Hub id downloaded into the Hugging Face cache (one-line error offline)."""
    path = Path(source)
    if path.exists():
        return path
    text = str(source)
    if not _HUB_ID.match(text):
        raise DawnDataError(path, "does not exist (expected a V-JEPA 2 folder, .pt file or Hub id)")
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        raise DawnDataError(
            text, "is not a local path, and huggingface_hub is not installed to fetch it from the Hub"
        ) from None
    try:
        local = snapshot_download(
            text, allow_patterns=["config.json", "*.safetensors", "*.safetensors.index.json", "*.bin*"]
        )
    except Exception as e:  # offline, unknown repository, no permission: all end the command the same way
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DawnDataError(
            text,
            f"is not a local path, and the Hugging Face Hub could not provide it ({type(e).__name__}: "
            f"{reason[:160]}); download it where the network allows and pass the folder",
        ) from None
    return Path(local)


def read_pretrained(source: str | Path, cfg: EncoderConfig) -> PretrainedEncoder:
    """Student and teacher encoder weights from a source (see the module docstring) for ``cfg``."""
    path = resolve_source(source)
    if path.is_dir():
        config_path = path / "config.json"
        if not config_path.is_file():
            raise DawnDataError(path, "no config.json (expected a Hugging Face VJEPA2Model folder)")
        try:
            found = encoder_config_from_hf(json.loads(config_path.read_text(encoding="utf-8")), cfg)
        except (ValueError, json.JSONDecodeError) as e:
            raise DawnDataError(config_path, str(e)) from None
        _check_arch(found, cfg, config_path)
        state = hf_to_encoder_state_dict(read_hf_state_dict(path), path)
        _fits(state, cfg, path)
        where = {"kind": "huggingface", "path": str(path), "given": str(source)}
        return PretrainedEncoder(state, state, where)
    entries = {}
    for which in ("encoder", "target_encoder"):
        try:
            entries[which] = read_official_state_dict(path, which)
        except DawnDataError as e:
            if "no '" not in e.problem:
                raise
    if not entries:
        raise DawnDataError(path, "holds neither an 'encoder' nor a 'target_encoder' state dict")
    student = entries.get("encoder", entries.get("target_encoder"))
    teacher = entries.get("target_encoder", student)
    for state in (student, teacher):
        _fits(state, cfg, path)
    return PretrainedEncoder(
        student, teacher, {"kind": "vjepa2-official", "path": str(path), "entries": sorted(entries)}
    )


def _fits(state: dict[str, Tensor], cfg: EncoderConfig, where: Path) -> None:
    with torch.device("meta"):
        probe = VJEPA2Encoder(cfg)
    own = probe.state_dict()
    wrong = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if wrong:
        k = wrong[0]
        raise DawnDataError(
            where,
            f"V-JEPA 2 weights do not fit the pipeline's [model.encoder]: {k} is "
            f"{tuple(state[k].shape)} in the file, {tuple(own[k].shape)} in the model",
        )


def pretrained_checkpoint(pipeline: PipelineConfig, source: str | Path, out: str | Path) -> Path:
    """Write a stage-0 checkpoint at ``out``: the pipeline's DAWN (seeded as stage 1 would build it) whose
    encoder and EMA teacher encoder are the pretrained weights. Returns the checkpoint folder."""
    from dawn_model.train.lineage import build_model

    weights = read_pretrained(source, pipeline.model.encoder)
    model = build_model(pipeline, pipeline.stage1.seed)
    load_encoder_weights(model.encoder, weights.student, source)
    teacher = VJEPA2Encoder(pipeline.model.encoder)
    load_encoder_weights(teacher, weights.teacher, source)
    state = {
        "stage": 0,
        "step": 0,
        "epoch": 0,
        "total_steps": 0,
        "metrics": {},
        "rng": [],
        "lineage": {"pretrained": weights.source},
        "pipeline": to_dict(pipeline),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    teacher_state = {f"encoder.{k}": v for k, v in teacher.state_dict().items()}
    return ckpt.write_checkpoint(out, model, state, teacher=teacher_state)
