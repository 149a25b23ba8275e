"""Stage 3: the World Predictor on cached resampler tokens.

Objective (``WorldObjective``): the world loss d(P(z, c), z_target), teacher-forced over the future frames,
action-free as in the paper's stage 3 (the predictor's action input is first trained in stage 4). Trained:
the predictor and the condition encoder; encoder and resampler are frozen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dawn_model.config import ModelConfig, PipelineConfig
from dawn_model.dawn import DAWN
from dawn_model.losses import world_loss
from dawn_model.train.latent_stage import LatentStageTask
from dawn_model.train.lineage import freeze_all_but


class WorldObjective(nn.Module):
    """forward(z (B, Nz, D), ego_status, command, z_target (B, F, Nz, D)) -> {"total", "world"}."""

    def __init__(self, model: DAWN) -> None:
        super().__init__()
        if model.predictor is None:
            raise ValueError(
                "the pipeline's model has no world predictor to train (it is the proposal only: "
                "[model.interaction] train_rounds = 0)"
            )
        self.model = model

    def forward(self, z: Tensor, ego_status: Tensor, command: Tensor, z_target: Tensor) -> dict[str, Tensor]:
        m = self.model
        c = m.conditioning(ego_status, command)
        steps = min(z_target.shape[1], m.cfg.predictor.target_frames)
        pred = m.predictor(z, c, None, z_target[:, :steps])
        loss = world_loss(pred, z_target[:, :steps], m.cfg.loss.world_distance)
        return {"total": m.cfg.loss.world * loss, "world": loss}


class Stage3Task(LatentStageTask):
    stage = 3
    level = "resampler"
    arrays = ("z", "z_target")
    inherits = ("encoder", "resampler", "conditioning")

    @staticmethod
    def trains(cfg: ModelConfig) -> tuple[str, ...]:
        return ("predictor", "conditioning")

    def __init__(
        self,
        pipeline: PipelineConfig,
        data: str | Path | None = None,
        cache: str | Path | None = None,
        init: str | Path | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(pipeline, data=data, cache=cache, init=init, **kwargs)
        self.train_module = WorldObjective(self.model)
        freeze_all_but(self.model, [getattr(self.model, n) for n in self.trains(pipeline.model)])

    def forward_inputs(
        self, batch: dict[str, Tensor], latents: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Any]:
        return {
            "z": latents["z"],
            "z_target": latents["z_target"],
            "ego_status": batch["ego_status"],
            "command": batch["command"],
        }
