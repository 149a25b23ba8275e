"""Where a stage starts from: the parent checkpoint it initialises from, its EMA teachers, and the record
of that ancestry written into every checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dawn_data.errors import DawnDataError
from dawn_model.config import ModelConfig, PipelineConfig, to_dict
from dawn_model.dawn import DAWN
from dawn_model.ema import make_teacher
from dawn_model.serialization import load_weights, read_config
from dawn_model.train import checkpoint as ckpt


def build_model(pipeline: PipelineConfig, seed: int) -> DAWN:
    """A freshly initialised DAWN of the pipeline's configuration (same seed, same weights)."""
    torch.manual_seed(seed)
    return DAWN(pipeline.model)


def _comparable(cfg: ModelConfig) -> dict[str, Any]:
    d = to_dict(cfg)
    # runtime switches that do not change any tensor
    for section, key in (("encoder", "checkpointing"), ("predictor", "checkpointing")):
        d[section].pop(key, None)
    d["denoiser"].pop("refine_start", None)  # where a solve starts, not a weight
    d.pop("interaction", None)
    d.pop("loss", None)
    d.pop("diffusion", None)
    return d


def check_same_architecture(directory: Path, stored: ModelConfig | None, wanted: ModelConfig) -> None:
    if stored is None:
        return
    a, b = _comparable(stored), _comparable(wanted)
    if a != b:
        diffs = [
            f"{sec}.{k}: checkpoint {a[sec].get(k)!r} vs pipeline {b[sec].get(k)!r}"
            for sec in sorted(set(a) | set(b))
            if isinstance(a.get(sec), dict)
            for k in sorted(set(a[sec]) | set(b.get(sec, {})))
            if a[sec].get(k) != b.get(sec, {}).get(k)
        ]
        raise DawnDataError(
            directory, "model configuration differs from the pipeline's: " + "; ".join(diffs[:6])
        )


class Parent:
    """A checkpoint a stage starts from (or none): its weights, teachers and identity."""

    def __init__(self, path: str | Path | None) -> None:
        self.path: Path | None = None
        self.state: dict[str, Any] = {}
        self.teacher: dict[str, Tensor] = {}
        self.sha256: str | None = None
        if path is not None:
            self.path = ckpt.resolve_checkpoint(path)
            self.state = ckpt.read_state(self.path)
            self.teacher = ckpt.read_tensors(self.path, ckpt.TEACHER_FILE)
            self.sha256 = ckpt.checkpoint_sha256(self.path)

    def __bool__(self) -> bool:
        return self.path is not None

    def load_into(self, model: DAWN) -> None:
        if self.path is None:
            return
        weights = self.path / ckpt.MODEL_FILE
        check_same_architecture(self.path, read_config(weights), model.cfg)
        load_weights(model, weights)

    def teacher_part(self, prefix: str) -> dict[str, Tensor]:
        """The teacher tensors under ``prefix.`` with the prefix removed."""
        p = prefix + "."
        return {k[len(p) :]: v for k, v in self.teacher.items() if k.startswith(p)}

    def record(self) -> dict[str, Any] | None:
        if self.path is None:
            return None
        return {
            "path": str(self.path.resolve()),
            "sha256": self.sha256,
            "stage": self.state.get("stage"),
            "step": self.state.get("step"),
        }


def teacher_from(student: nn.Module, stored: dict[str, Tensor], source: Path | None, name: str) -> nn.Module:
    """The EMA teacher of ``student``: the stored one when the parent has it, else a copy of the student."""
    teacher = make_teacher(student)
    if stored:
        missing, unexpected = teacher.load_state_dict(stored, strict=False)
        if missing or unexpected:
            raise DawnDataError(
                source,
                f"teacher {name} does not fit the model: missing {missing[:3]}, unexpected {unexpected[:3]}",
            )
    return teacher


def prefixed(prefix: str, module: nn.Module | None) -> dict[str, Tensor]:
    if module is None:
        return {}
    return {f"{prefix}.{k}": v for k, v in module.state_dict().items()}


def freeze_all_but(model: nn.Module, trained: list[nn.Module]) -> None:
    """requires_grad only for the parameters of ``trained`` (what the stage optimises)."""
    model.requires_grad_(False)
    for module in trained:
        module.requires_grad_(True)
