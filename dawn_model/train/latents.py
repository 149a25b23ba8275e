"""Latents of windows, from video: the one computation behind ``dawn-data cache-latents`` and the
online (uncached) path of stages 2-4, so that cached and recomputed tokens are the same numbers.

* ``dense``: the student encoder's tokens of the context clip, (N, D_enc)                  (stage 2)
* ``z``: the student resampler's latents of the context clip, (Nz, D)                    (stages 3, 4)
* ``z_target[f]``: the teacher encoder + resampler latents of the clip of ``history``
  frames ending at future frame f + 1 (f = 0 ... F-1), (F, Nz, D)                        (stages 3, 4)
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch
from torch import Tensor, nn

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.reader_pool import ReaderPool, read_frames
from dawn_model.config import ModelConfig
from dawn_model.dawn import DAWN, encode_clip
from dawn_model.serialization import read_config
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.lineage import Parent, teacher_from
from dawn_model.train.loop import autocast_dtype
from dawn_model.train.video_data import clip_tensor

LEVEL_ARRAYS = {"encoder": ("dense",), "resampler": ("z", "z_target")}


@dataclass
class LatentModels:
    """Frozen student and teacher modules that turn clips into latents, on one device."""

    cfg: ModelConfig
    encoder: nn.Module
    resampler: nn.Module | None
    teacher_encoder: nn.Module | None
    teacher_resampler: nn.Module | None
    device: torch.device
    amp: torch.dtype | None = None
    parent: Parent | None = None

    def _autocast(self):
        if self.amp is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp)

    @torch.no_grad()
    def dense(self, video: Tensor) -> Tensor:
        """video (B, 3, T, H, W) -> student encoder tokens (B, N, D_enc) float32."""
        with self._autocast():
            return self.encoder(video).float()

    @torch.no_grad()
    def context(self, video: Tensor) -> Tensor:
        """video (B, 3, T, H, W) -> student latents z (B, Nz, D) float32."""
        with self._autocast():
            return encode_clip(self.encoder, self.resampler, video).float()

    @torch.no_grad()
    def target(self, video: Tensor) -> Tensor:
        """video (B, 3, T, H, W) -> teacher latents (B, Nz, D) float32."""
        with self._autocast():
            return encode_clip(self.teacher_encoder, self.teacher_resampler, video).float()

    def shapes(self, level: str, future: int) -> dict[str, tuple[int, ...]]:
        enc, res = self.cfg.encoder, self.cfg.resampler
        if level == "encoder":
            return {"dense": (enc.num_tokens, enc.dim)}
        return {"z": (res.num_latents, res.latent_dim), "z_target": (future, res.num_latents, res.latent_dim)}

    @torch.no_grad()
    def window_latents(self, level: str, frames: Tensor, history: int) -> dict[str, Tensor]:
        """Latents of windows from their frames: uint8 (B, history [+ F], H, W, 3) -> float32 arrays."""
        video = clip_tensor(frames, self.device)  # (B, 3, T, H, W)
        if level == "encoder":
            return {"dense": self.dense(video[:, :, :history])}
        future = video.shape[2] - history
        if future == 0:  # no future frames given: the context alone
            return {"z": self.context(video[:, :, :history])}
        b = video.shape[0]
        clips = torch.stack([video[:, :, f + 1 : f + 1 + history] for f in range(future)], dim=1)
        z_target = self.target(clips.flatten(0, 1)).unflatten(0, (b, future))  # (B, F, Nz, D)
        return {"z": self.context(video[:, :, :history]), "z_target": z_target}


def load_latent_models(
    checkpoint: str | Path,
    level: str,
    device: torch.device,
    precision: str = "bf16",
    cfg: ModelConfig | None = None,
) -> LatentModels:
    """The frozen modules a cache level needs, from a training checkpoint (its model + EMA teachers)."""
    if level not in LEVEL_ARRAYS:
        raise DawnDataError(None, f"unknown level {level!r}; use encoder or resampler")
    parent = Parent(checkpoint)
    weights = parent.path / ckpt.MODEL_FILE
    cfg = cfg or read_config(weights)
    if cfg is None:
        raise DawnDataError(weights, "weights carry no model configuration")
    model = DAWN(cfg)
    parent.load_into(model)
    teacher_enc = teacher_res = None
    resampler = None
    if level == "resampler":
        if not parent.teacher_part("encoder") or not parent.teacher_part("resampler"):
            raise DawnDataError(
                parent.path,
                "has no EMA teacher encoder and resampler; resampler-level latents need a "
                "stage-2 (or later) checkpoint",
            )
        resampler = model.resampler
        teacher_enc = teacher_from(model.encoder, parent.teacher_part("encoder"), parent.path, "encoder")
        teacher_res = teacher_from(
            model.resampler, parent.teacher_part("resampler"), parent.path, "resampler"
        )
    modules = [m for m in (model.encoder, resampler, teacher_enc, teacher_res) if m is not None]
    for m in modules:
        m.to(device).eval().requires_grad_(False)
    return LatentModels(
        cfg=cfg,
        encoder=model.encoder,
        resampler=resampler,
        teacher_encoder=teacher_enc,
        teacher_resampler=teacher_res,
        device=device,
        amp=autocast_dtype(precision, device),
        parent=parent,
    )


def _batched(fn, clips: list[np.ndarray], batch_size: int, device: torch.device) -> np.ndarray:
    out = []
    for i in range(0, len(clips), batch_size):
        video = clip_tensor(torch.from_numpy(np.stack(clips[i : i + batch_size])), device)
        out.append(fn(video).cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


def shard_latents(
    models: LatentModels,
    level: str,
    dataset: Dataset,
    windows: pl.DataFrame,
    history: int,
    future: int,
    pool: ReaderPool,
    batch_size: int = 16,
    chunk: int = 128,
) -> dict[str, np.ndarray]:
    """Latents of a run of windows (rows in the given order), decoding each log's frames once.

    Clips shared by windows (the clip ending at frame k is the context of the window anchored at k and a
    target of the windows anchored before it) are encoded once.
    """
    shapes = models.shapes(level, future)
    out = {name: np.empty((windows.height, *shape), np.float32) for name, shape in shapes.items()}
    cameras = dict(zip(dataset.logs["log_id"].to_list(), dataset.logs["camera"].to_list()))
    logs = windows["log_id"].to_list()
    anchors = windows["anchor_frame"].to_numpy().astype(np.int64)
    start = 0
    while start < len(logs):
        stop = start
        while stop < len(logs) and logs[stop] == logs[start] and stop - start < chunk:
            stop += 1
        log, a = logs[start], anchors[start:stop]
        lo = int(a.min()) - history + 1
        hi = int(a.max()) + (future if level == "resampler" else 0)
        video = dataset.root / "videos" / cameras[log] / f"{log}.mp4"
        frames = read_frames(pool, video, lo, hi)  # (n, H, W, 3) uint8, frame lo first

        def clip(end: int, frames: np.ndarray = frames, lo: int = lo) -> np.ndarray:
            return frames[end - history + 1 - lo : end + 1 - lo]

        rows = np.arange(start, stop)
        if level == "encoder":
            out["dense"][rows] = _batched(models.dense, [clip(int(e)) for e in a], batch_size, models.device)
        else:
            out["z"][rows] = _batched(models.context, [clip(int(e)) for e in a], batch_size, models.device)
            ends = sorted({int(e) + f for e in a for f in range(1, future + 1)})
            lat = _batched(models.target, [clip(e) for e in ends], batch_size, models.device)
            where = {e: i for i, e in enumerate(ends)}
            for r, e in zip(rows, a):
                out["z_target"][r] = lat[[where[int(e) + f] for f in range(1, future + 1)]]
        start = stop
    return out


def describe_checkpoint(models: LatentModels) -> dict[str, Any]:
    parent = models.parent
    return {"path": str(parent.path.resolve()), "sha256": parent.sha256, "stage": parent.state.get("stage")}
