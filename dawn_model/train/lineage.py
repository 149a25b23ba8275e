"""Where a stage starts from: the parent checkpoint it initialises from, its EMA teachers, and the record
of that ancestry written into every checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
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


# config sections that shape each top-level module of DAWN
_SECTIONS = {
    "encoder": ("encoder",),
    "resampler": ("resampler",),
    "conditioning": ("conditioning",),
    "predictor": ("predictor",),
    "denoiser": ("denoiser", "trajectory"),
    "action_head": ("denoiser",),
}
# keys that do not change any tensor of the module (runtime switches, stage-2-only parts)
_NOT_WEIGHTS = {
    "encoder": ("checkpointing",),
    "predictor": ("checkpointing",),
    "denoiser": ("refine_start",),
    "resampler": ("aux_planner", "aux_ego_status", "decoder_layers"),
}


def _comparable(cfg: ModelConfig, modules: tuple[str, ...] | None) -> dict[str, Any]:
    d = to_dict(cfg)
    sections = set(d) if modules is None else {s for m in modules for s in _SECTIONS.get(m, ())}
    sections -= {"interaction", "loss", "diffusion"}  # shapes that depend on them are checked on load
    out = {}
    for name in sorted(sections):
        section = dict(d[name])
        for key in _NOT_WEIGHTS.get(name, ()):
            section.pop(key, None)
        out[name] = section
    return out


def check_same_architecture(
    directory: Path, stored: ModelConfig | None, wanted: ModelConfig, modules: tuple[str, ...] | None = None
) -> None:
    """Refuse a parent whose configuration of ``modules`` (None: all) differs from the pipeline's."""
    if stored is None:
        return
    a, b = _comparable(stored, modules), _comparable(wanted, modules)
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

    def load_into(self, model: DAWN, modules: tuple[str, ...] | None = None) -> None:
        """Load the parent's weights into ``model``: all of them (``modules`` None, strict), or only the
        named top-level modules that ``model`` has (the modules a stage inherits; the rest keep their
        initialisation). A named module the parent lacks is refused."""
        if self.path is None:
            return
        weights = self.path / ckpt.MODEL_FILE
        if modules is not None:
            modules = tuple(m for m in modules if getattr(model, m, None) is not None)
        check_same_architecture(self.path, read_config(weights), model.cfg, modules)
        if modules is None:
            load_weights(model, weights)
            return
        tensors = load_file(str(weights))
        for name in modules:
            part = unprefixed(name, tensors)
            if not part:
                raise DawnDataError(self.path, f"holds no {name} weights for this stage to start from")
            module = getattr(model, name)
            own = module.state_dict()
            wrong = [k for k in part if k in own and own[k].shape != part[k].shape]
            missing, unexpected = sorted(set(own) - set(part)), sorted(set(part) - set(own))
            if wrong or missing or unexpected:
                example = (wrong or missing or unexpected)[0]
                raise DawnDataError(weights, f"{name} weights do not fit the model (e.g. {name}.{example})")
            module.load_state_dict(part)
        for key in ("normalizer.mean", "normalizer.std", "anchors"):  # fitted statistics travel too
            target = model.state_dict().get(key)
            if key in tensors and target is not None and target.shape == tensors[key].shape:
                target.copy_(tensors[key])

    def teacher_part(self, prefix: str) -> dict[str, Tensor]:
        """The teacher tensors under ``prefix.`` with the prefix removed."""
        return unprefixed(prefix, self.teacher)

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


def unprefixed(prefix: str, tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    """The tensors under ``prefix.`` with the prefix removed: what ``prefixed`` stored for one module."""
    p = prefix + "."
    return {k[len(p) :]: v for k, v in tensors.items() if k.startswith(p)}


def freeze_all_but(model: nn.Module, trained: list[nn.Module]) -> None:
    """requires_grad only for the parameters of ``trained`` (what the stage optimises)."""
    model.requires_grad_(False)
    for module in trained:
        module.requires_grad_(True)
