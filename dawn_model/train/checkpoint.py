"""Training checkpoints: safetensors weights, a JSON sidecar, the optimiser state apart, written atomically.

A checkpoint is a folder::

    model.safetensors     the DAWN state dict with its model configuration in the metadata
                          (``dawn_model.serialization`` format: ``load_model`` opens it directly)
    teacher.safetensors   EMA teachers (``encoder.*``, ``resampler.*``), once a stage has trained one
    extra.safetensors     modules that only exist during a stage (the stage-1 mask-token predictor)
    optimizer.pt          AdamW state (``torch.load(weights_only=True)`` reads it back)
    state.json            stage, step, epoch, pipeline configuration, RNG states of every rank, lineage

It is assembled in a hidden temporary sibling and renamed into place, so a killed process leaves either
the previous checkpoint or the new one, never half of one. A run folder keeps its periodic checkpoints
under ``checkpoints/step-NNNNNNNN`` and the finished stage under ``final``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from dawn_data.errors import DawnDataError

FORMAT = "dawn-train-checkpoint"
VERSION = 1
MODEL_FILE, TEACHER_FILE, EXTRA_FILE = "model.safetensors", "teacher.safetensors", "extra.safetensors"
OPTIMIZER_FILE, STATE_FILE = "optimizer.pt", "state.json"
STEP_PREFIX = "step-"


# RNG states ------------------------------------------------------------------------------------------
def _b64(t: Tensor) -> str:
    return base64.b64encode(t.cpu().numpy().tobytes()).decode("ascii")


def _unb64(s: str) -> Tensor:
    return torch.frombuffer(bytearray(base64.b64decode(s)), dtype=torch.uint8).clone()


def rng_state() -> dict[str, Any]:
    """The global RNG states of this process (Python, NumPy, torch CPU and CUDA) as JSON values."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "torch": _b64(torch.get_rng_state()),
    }
    if torch.cuda.is_available():
        state["cuda"] = [_b64(s) for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(_unb64(state["torch"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([_unb64(s) for s in cuda])


# writing -----------------------------------------------------------------------------------------------
def _cpu(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.detach().contiguous().cpu() for k, v in tensors.items()}


def write_checkpoint(
    directory: str | Path,
    model: torch.nn.Module,
    state: dict[str, Any],
    teacher: dict[str, Tensor] | None = None,
    extra: dict[str, Tensor] | None = None,
    optimizer: dict[str, Any] | None = None,
) -> Path:
    """Write a complete checkpoint folder at ``directory`` atomically (replacing one that is there)."""
    from dawn_model.serialization import save_model

    directory = Path(directory)
    tmp = directory.with_name(f".{directory.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_model(model, tmp / MODEL_FILE)
    if teacher:
        save_file(_cpu(teacher), str(tmp / TEACHER_FILE), metadata={"format": FORMAT})
    if extra:
        save_file(_cpu(extra), str(tmp / EXTRA_FILE), metadata={"format": FORMAT})
    if optimizer is not None:
        torch.save(optimizer, tmp / OPTIMIZER_FILE)
    doc = {"format": FORMAT, "version": VERSION, **state}
    (tmp / STATE_FILE).write_text(json.dumps(doc, indent=1, sort_keys=True), encoding="utf-8")
    if directory.exists():
        old = directory.with_name(f".{directory.name}.old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(directory, old)
        os.replace(tmp, directory)
        shutil.rmtree(old)
    else:
        os.replace(tmp, directory)
    return directory


def step_dir(run: str | Path, step: int) -> Path:
    return Path(run) / "checkpoints" / f"{STEP_PREFIX}{step:08d}"


def list_checkpoints(run: str | Path) -> list[Path]:
    """Complete periodic checkpoints of a run, oldest first."""
    root = Path(run) / "checkpoints"
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(STEP_PREFIX)]
    found = [p for p in found if (p / STATE_FILE).is_file() and (p / MODEL_FILE).is_file()]
    return sorted(found, key=lambda p: int(p.name[len(STEP_PREFIX) :]))


def latest_checkpoint(run: str | Path) -> Path | None:
    found = list_checkpoints(run)
    return found[-1] if found else None


def prune_checkpoints(run: str | Path, keep: int) -> None:
    """Delete all but the newest ``keep`` periodic checkpoints."""
    found = list_checkpoints(run)
    for path in found[: max(0, len(found) - keep)]:
        shutil.rmtree(path, ignore_errors=True)


# reading -----------------------------------------------------------------------------------------------
def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder from a checkpoint folder, a run folder (its ``final``, else its newest
    checkpoint) or a ``model.safetensors`` inside a checkpoint."""
    path = Path(path)
    if path.is_file() and path.name == MODEL_FILE:
        path = path.parent
    if (path / MODEL_FILE).is_file() and (path / STATE_FILE).is_file():
        return path
    if (path / "final" / MODEL_FILE).is_file():
        return path / "final"
    latest = latest_checkpoint(path)
    if latest is not None:
        return latest
    raise DawnDataError(path, f"not a training checkpoint (no {MODEL_FILE} with {STATE_FILE})")


def read_state(directory: str | Path) -> dict[str, Any]:
    path = Path(directory) / STATE_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DawnDataError(path, "checkpoint has no state file") from None
    except json.JSONDecodeError as e:
        raise DawnDataError(path, f"invalid JSON: {e}") from None
    if doc.get("format") != FORMAT:
        raise DawnDataError(path, f"not a DAWN training checkpoint (format {doc.get('format')!r})")
    if doc.get("version") != VERSION:
        raise DawnDataError(path, f"checkpoint version {doc.get('version')} is not {VERSION}")
    return doc


def read_tensors(directory: str | Path, name: str) -> dict[str, Tensor]:
    """The tensors of ``name`` (TEACHER_FILE, EXTRA_FILE, MODEL_FILE) in a checkpoint; {} if absent."""
    path = Path(directory) / name
    if not path.exists():
        return {}
    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise DawnDataError(path, f"not a readable safetensors file: {e}") from None


def read_optimizer(directory: str | Path, device: torch.device | str = "cpu") -> dict[str, Any] | None:
    path = Path(directory) / OPTIMIZER_FILE
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise DawnDataError(path, f"cannot read optimiser state: {e}") from None


def checkpoint_sha256(directory: str | Path) -> str:
    """Identity of a checkpoint's weights: sha256 over model.safetensors then teacher.safetensors.

    Caches and later stages record it, so that latents are never mixed with weights they did not come from.
    Each file's JSON header is hashed in canonical form (sorted keys): safetensors writes its metadata map in
    an arbitrary order, so two saves of the same weights can differ in their header bytes alone.
    """
    directory = Path(directory)
    h = hashlib.sha256()
    for name in (MODEL_FILE, TEACHER_FILE):
        path = directory / name
        if not path.exists():
            continue
        h.update(name.encode())
        with path.open("rb") as f:
            size = f.read(8)
            try:
                header = json.loads(f.read(int.from_bytes(size, "little")))
            except (ValueError, UnicodeDecodeError):
                raise DawnDataError(path, "not a readable safetensors file (bad header)") from None
            h.update(json.dumps(header, sort_keys=True).encode())
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
