"""DAWN weights as safetensors: the state dict plus the model configuration in the file's metadata."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from dawn_data.errors import DawnDataError
from dawn_data.staging import atomic_path
from dawn_model.config import ModelConfig, model_from_dict, to_dict
from dawn_model.dawn import DAWN

FORMAT = "dawn-model"


def save_model(model: DAWN, path: str | Path) -> None:
    """Write ``model``'s weights and buffers to ``path`` atomically (temporary sibling, then rename)."""
    path = Path(path)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    metadata = {"format": FORMAT, "config": json.dumps(to_dict(model.cfg))}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def read_config(path: str | Path) -> ModelConfig | None:
    """The model configuration stored in a weights file, or None if it carries none."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (OSError, SafetensorError) as e:
        raise DawnDataError(path, f"not a readable safetensors file: {e}") from None
    if "config" not in meta:
        return None
    try:
        return model_from_dict(json.loads(meta["config"]))
    except (json.JSONDecodeError, DawnDataError) as e:
        raise DawnDataError(path, f"stored model configuration is invalid: {e}") from None


def load_weights(model: DAWN, path: str | Path, strict: bool = True) -> None:
    """Load a weights file into ``model``; a mismatch of names or shapes raises ``DawnDataError``."""
    path = Path(path)
    if not path.is_file():
        raise DawnDataError(path, "weights file does not exist")
    try:
        tensors = load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise DawnDataError(path, f"not a readable safetensors file: {e}") from None
    own = model.state_dict()
    wrong = [k for k, v in tensors.items() if k in own and own[k].shape != v.shape]
    if wrong:
        k = wrong[0]
        raise DawnDataError(
            path,
            f"{len(wrong)} tensors do not match the model, e.g. {k}: {tuple(tensors[k].shape)} "
            f"vs {tuple(own[k].shape)}",
        )
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if strict and (missing or unexpected):
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        raise DawnDataError(path, "weights do not fit the model: " + ", ".join(parts))


def load_model(path: str | Path, cfg: ModelConfig | None = None, device: str | torch.device = "cpu") -> DAWN:
    """Build a DAWN from the configuration stored in ``path`` (or ``cfg``) and load its weights."""
    cfg = cfg or read_config(path)
    if cfg is None:
        raise DawnDataError(path, "weights file carries no model configuration; pass the pipeline")
    model = DAWN(cfg)
    load_weights(model, path)
    return model.to(device)
