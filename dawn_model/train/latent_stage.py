"""What stages 2, 3 and 4 share: latents from a cache (or computed online), the parent checkpoint, the
training windows with their targets. Each stage adds its objective (the module the optimiser sees).

The windows, their conditions (ego status, command), targets (future poses) and, online, their clips are
read through ``dawn_data.window_dataset.WindowDataset``: a planner trained on that dataset sees the very
inputs DAWN trains on.

The parent is the checkpoint the latents were made with (the cache manifest names it and its sha256 is
checked), or ``--init``. Online mode (``--data`` without ``--cache``) encodes the windows' frames on the
device with the parent's frozen encoder / resampler and EMA teachers: the same computation the cache
stores, done at every step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.latent_cache import LatentCache
from dawn_data.window_dataset import WindowDataset
from dawn_model.config import ModelConfig, PipelineConfig
from dawn_model.train.distributed import DistEnv
from dawn_model.train.latent_data import CachedWindows, collate_windows, to_device
from dawn_model.train.latents import LatentModels
from dawn_model.train.lineage import Parent, build_model, teacher_from
from dawn_model.train.loop import Task, autocast_dtype, step_generator

TARGET_FIELDS = ("ego_status", "command", "future_poses")


def seconds(first: int, last: int, fps: float) -> list[float]:
    """Frames ``first..last`` relative to the anchor, in seconds (``WindowDataset``'s offsets)."""
    return [k / fps for k in range(first, last + 1)]


class LatentStageTask(Task):
    level: str  # cache level the stage reads: "encoder" or "resampler"
    arrays: tuple[str, ...]
    inherits: tuple[str, ...]  # DAWN modules loaded from the parent; the others start initialised

    @staticmethod
    def trains(cfg: ModelConfig) -> tuple[str, ...]:
        """The DAWN modules the stage optimises (every other one is frozen)."""
        raise NotImplementedError

    def __init__(
        self,
        pipeline: PipelineConfig,
        data: str | Path | None = None,
        cache: str | Path | None = None,
        init: str | Path | None = None,
        split: str | None = "train",
        num_workers: int = 0,
        precision: str | None = None,
        stride: int | None = None,
    ) -> None:
        cfg = pipeline.stage(self.stage)
        self.pipeline = pipeline
        if cache is None and data is None:
            raise DawnDataError(
                None, f"stage {self.stage} needs --cache (or --data with --init to encode online)"
            )
        self.cache = LatentCache(cache) if cache is not None else None
        if self.cache is not None:
            self.cache.check(level=self.level)
        ds = Dataset(data if data is not None else self.cache.dataset_path)
        if self.cache is not None:
            self.cache.check(dataset=ds)
        parent = (
            init if init is not None else (self.cache.manifest["checkpoint"]["path"] if self.cache else None)
        )
        if parent is None:
            raise DawnDataError(
                None, f"stage {self.stage} without a cache needs --init (the checkpoint to encode with)"
            )
        self.parent = Parent(parent)
        self.check_parent()
        self.model = build_model(pipeline, cfg.seed)
        self.parent.load_into(self.model, self.inherits)
        self.teacher_tensors = dict(self.parent.teacher)

        data_cfg, cond = pipeline.data, pipeline.model.conditioning
        history, future = data_cfg.history, data_cfg.future
        if self.cache is not None:
            self.check_shapes()
        fields, delta_s = list(TARGET_FIELDS), {"future_poses": seconds(1, data_cfg.poses, ds.fps)}
        if self.cache is None:  # online: the context clip, and the future frames the teachers encode
            fields.append("clip")
            delta_s["clip"] = seconds(1 - history, future if "z_target" in self.arrays else 0, ds.fps)
        self.windows_data = WindowDataset(
            ds.root,
            history,
            future,
            stride=stride,
            split=split,
            fields=fields,
            delta_s=delta_s,
            ego_features=cond.ego_features,
            history_poses=cond.history_poses,
            windows=self.cache.index if self.cache is not None else None,
        )
        self.windows = self.windows_data.windows
        self.dataset_root = ds.root
        if self.cache is not None:
            self.dataset = CachedWindows(self.cache, self.windows_data, self.arrays)
            self.latents: LatentModels | None = None
        else:
            self.dataset = self.windows_data
            self.latents = self.online_models(precision or cfg.precision)
        self.collate = collate_windows
        self.num_workers = num_workers

    # hooks of the concrete stages ------------------------------------------------------------------------
    def check_parent(self) -> None:
        """Refuse a parent checkpoint that does not belong to the cache."""
        if self.cache is not None and self.parent.sha256 != self.cache.checkpoint_sha256:
            raise DawnDataError(
                self.parent.path,
                f"is not the checkpoint the cache {self.cache.path} was built with "
                f"(sha256 {str(self.parent.sha256)[:12]} vs {self.cache.checkpoint_sha256[:12]})",
            )

    def forward_inputs(
        self, batch: dict[str, Tensor], latents: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Any]:
        raise NotImplementedError

    # shared ----------------------------------------------------------------------------------------------
    def check_shapes(self) -> None:
        """The cached arrays this stage reads have the shapes the pipeline's model expects."""
        res, enc = self.pipeline.model.resampler, self.pipeline.model.encoder
        steps = self.pipeline.model.rollout_steps
        for name in self.arrays:
            shape = tuple(self.cache.shapes[name])
            expected = {
                "dense": (enc.num_tokens, enc.dim),
                "z": (res.num_latents, res.latent_dim),
                "z_target": (shape[0], res.num_latents, res.latent_dim),
            }[name]
            if name == "z_target" and shape[0] < steps:
                raise DawnDataError(
                    self.cache.path,
                    f"z_target holds {shape[0]} future frames; the rollout horizon needs {steps}",
                )
            if shape != expected:
                raise DawnDataError(
                    self.cache.path,
                    f"{name} has shape {shape} per window, the pipeline's model expects {expected}",
                )

    def online_models(self, precision: str) -> LatentModels:
        model = self.model
        teacher_enc = teacher_res = None
        if self.level == "resampler":
            enc_t, res_t = self.parent.teacher_part("encoder"), self.parent.teacher_part("resampler")
            if not enc_t or not res_t:
                raise DawnDataError(self.parent.path, "has no EMA teachers to compute z_target online")
            teacher_enc = teacher_from(model.encoder, enc_t, self.parent.path, "encoder")
            teacher_res = teacher_from(model.resampler, res_t, self.parent.path, "resampler")
        return LatentModels(
            cfg=model.cfg,
            encoder=model.encoder,
            resampler=model.resampler if self.level == "resampler" else None,
            teacher_encoder=teacher_enc,
            teacher_resampler=teacher_res,
            device=torch.device("cpu"),
            amp=None,
            parent=self.parent,
        )

    def to(self, device: torch.device) -> None:
        self.model.to(device)
        if self.latents is not None:
            for m in (self.latents.teacher_encoder, self.latents.teacher_resampler):
                if m is not None:
                    m.to(device)
            self.latents.device = device
            self.latents.amp = autocast_dtype(self.pipeline.stage(self.stage).precision, device)

    def inputs(self, batch: dict[str, Tensor], step: int, env: DistEnv, seed: int) -> dict[str, Any]:
        if self.latents is not None:
            frozen = (self.latents.encoder, self.latents.resampler)
            modes = [m.training for m in frozen if m is not None]
            for m in frozen:
                if m is not None:
                    m.eval()
            latents = self.latents.window_latents(self.level, batch["clip"], self.pipeline.data.history)
            for m, mode in zip([m for m in frozen if m is not None], modes):
                m.train(mode)
        else:
            latents = to_device(batch, env.device, self.arrays)
        targets = to_device(batch, env.device, TARGET_FIELDS)
        targets["trajectory"] = targets.pop("future_poses")  # the objectives' name for the planning target
        return self.forward_inputs(targets, latents, step_generator(seed, step, env.rank))

    def fit_normalizer(self) -> None:
        """Fit the trajectory normaliser and mode anchors to the training windows (resume restores them).

        A corpus without enough future poses (fewer than two per horizon step) keeps the configured
        statistics of [model.trajectory]."""
        poses = self.pipeline.data.poses  # the `future_poses` a batch holds
        traj = torch.from_numpy(np.ascontiguousarray(self.windows_data.targets.trajectory[:, :poses]))
        valid = torch.isfinite(traj).all(-1).sum(0)  # (H,) windows with each pose
        if int(valid.min()) >= 2:
            self.model.fit_trajectories(traj)

    def teacher_state(self) -> dict[str, Tensor]:
        return dict(self.teacher_tensors)

    def load_state(self, teacher: dict[str, Tensor], extra: dict[str, Tensor]) -> None:
        self.teacher_tensors = dict(teacher)

    def describe(self) -> dict[str, Any]:
        latents: dict[str, Any]
        if self.cache is not None:
            latents = {
                "cache": str(self.cache.path.resolve()),
                "level": self.level,
                "checkpoint_sha256": self.cache.checkpoint_sha256,
                "dataset_fingerprint": self.cache.manifest["dataset"]["fingerprint"],
            }
        else:
            latents = {
                "online": str(Path(self.dataset_root).resolve()),
                "level": self.level,
                "checkpoint_sha256": self.parent.sha256,
            }
        return {"latents": latents, "parent": self.parent.record(), "windows": self.windows.height}
