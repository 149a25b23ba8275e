"""Stage 2: the Auto-Encoder Resampler on dense encoder tokens, with its teacher by EMA.

Objective (``ResamplerObjective``): reconstruction of the dense tokens from the latent bottleneck z by the
resampler's decoder, plus the auxiliary diffusion planner on z (one denoising step of the noised ground-truth
trajectory), which keeps the bottleneck action-relevant. Decoder and auxiliary planner exist only in this
stage: they are saved with the stage's checkpoints (``extra.safetensors``), not in the DAWN model. Trained:
the resampler, its decoder, the auxiliary planner and the condition encoder; the encoder is frozen (its
tokens come from the cache). The teacher resampler follows by EMA; the parent's teacher encoder is carried
through unchanged, so the stage-2 checkpoint holds everything a resampler-level cache needs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dawn_model.config import ModelConfig, PipelineConfig
from dawn_model.dawn import DAWN
from dawn_model.ema import ema_update
from dawn_model.losses import Distance, reconstruction_loss
from dawn_model.modules.action_head import ActionHead
from dawn_model.modules.denoiser import PROPOSAL, ActionDenoiser
from dawn_model.modules.resampler import ResamplerDecoder
from dawn_model.train.latent_stage import LatentStageTask
from dawn_model.train.lineage import freeze_all_but, prefixed, teacher_from, unprefixed
from dawn_model.train.planning import PlanningTargets, denoise_step


def mean_window_control(dense: Tensor, kind: Distance) -> Tensor:
    """The control of the reconstruction: the loss of a decoder that ignores z and writes the corpus's
    mean window, estimated from a batch of dense tokens (B, N, D), B >= 2. Reconstruction at this level
    means z carries nothing of the image.

    Against the batch's own mean every deviation shrinks by (B - 1) / B, since the mean contains the
    window; the estimate undoes that: B / (B - 1) for the squared error (unbiased), its square root for
    the L1 distances (unbiased for Gaussian deviations)."""
    b = dense.shape[0]
    if b < 2:
        return dense.new_tensor(float("nan"))
    mean_window = dense.mean(dim=0, keepdim=True).expand_as(dense)
    shrink = b / (b - 1)
    return reconstruction_loss(mean_window, dense, kind) * (shrink if kind == "mse" else shrink**0.5)


class ResamplerObjective(nn.Module):
    """The resampler R with its stage-2 decoder and auxiliary planner; forward returns the stage-2 losses."""

    def __init__(self, model: DAWN, seed: int = 0) -> None:
        super().__init__()
        cfg = model.cfg
        res, enc, den = cfg.resampler, cfg.encoder, cfg.denoiser
        if model.resampler is None:
            raise ValueError("the pipeline has no resampler to train ([model.resampler] enabled = false)")
        self.model = model
        torch.manual_seed(seed + 2)
        self.decoder = ResamplerDecoder(res, enc.dim, enc.num_tokens)
        self.aux_denoiser = self.aux_head = None
        if res.aux_planner:  # reads the context z only, like the proposal of the main planner
            self.aux_denoiser = ActionDenoiser(
                den, cfg.trajectory.poses, res.latent_dim, res.num_latents, den.dim, 0, 0
            )
            self.aux_head = ActionHead(den.dim)

    def stage_modules(self) -> dict[str, nn.Module]:
        """The modules that exist only in this stage, by checkpoint prefix."""
        out = {"decoder": self.decoder}
        if self.aux_denoiser is not None:
            out.update(aux_denoiser=self.aux_denoiser, aux_head=self.aux_head)
        return out

    def load_stage_modules(self, extra: dict[str, Tensor]) -> None:
        """Load the stage modules from a checkpoint's extra tensors (``extra.safetensors``)."""
        for name, module in self.stage_modules().items():
            module.load_state_dict(unprefixed(name, extra))

    def forward(
        self,
        dense: Tensor,
        ego_status: Tensor | None = None,
        command: Tensor | None = None,
        trajectory: Tensor | None = None,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """dense (B, N, D_enc) encoder tokens; the auxiliary planner needs ego_status, command, trajectory."""
        m, lcfg = self.model, self.model.cfg.loss
        z = m.resampler.encode(dense)  # (B, Nz, D)
        target = dense.detach()
        rec = reconstruction_loss(self.decoder(z), target, lcfg.reconstruction_distance)
        with torch.no_grad():
            baseline = mean_window_control(target, lcfg.reconstruction_distance)
        out = {"reconstruction": rec, "reconstruction_mean_baseline": baseline}
        total = lcfg.reconstruction * rec
        if self.aux_denoiser is not None and trajectory is not None:
            if ego_status is None or command is None:
                raise ValueError("the auxiliary planner needs ego_status and command")
            if not m.cfg.resampler.aux_ego_status:
                ego_status = torch.full_like(ego_status, float("nan"))  # read as unknown
            c = m.conditioning(ego_status, command)
            gt = PlanningTargets(m, trajectory, mask)
            kv = self.aux_denoiser.project_memory(self.aux_denoiser.memory(c, context=z))
            planner = (self.aux_denoiser, self.aux_head)
            poses, logits = denoise_step(m, planner, c, kv, gt.x0, PROPOSAL, None, generator)
            plan = gt.loss(poses, logits)
            out["aux_planning"], out["aux_l2"] = plan["total"], plan["l2"]
            total = total + lcfg.aux_planning * plan["total"]
        out["total"] = total
        return out


class Stage2Task(LatentStageTask):
    stage = 2
    level = "encoder"
    arrays = ("dense",)
    inherits = ("encoder",)

    @staticmethod
    def trains(cfg: ModelConfig) -> tuple[str, ...]:
        return ("resampler", "conditioning") if cfg.resampler.aux_planner else ("resampler",)

    def __init__(
        self,
        pipeline: PipelineConfig,
        data: str | Path | None = None,
        cache: str | Path | None = None,
        init: str | Path | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(pipeline, data=data, cache=cache, init=init, **kwargs)
        m = self.model
        self.teacher = teacher_from(
            m.resampler, self.parent.teacher_part("resampler"), self.parent.path, "resampler"
        )
        self.objective = ResamplerObjective(m, pipeline.stage2.seed)
        self.train_module = self.objective
        if pipeline.model.resampler.aux_planner:
            self.fit_normalizer()
        freeze_all_but(m, [getattr(m, n) for n in self.trains(pipeline.model)])

    def to(self, device: torch.device) -> None:
        super().to(device)
        self.objective.to(device)
        self.teacher.to(device)

    def forward_inputs(
        self, batch: dict[str, Tensor], latents: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Any]:
        return {"dense": latents["dense"], **batch, "generator": generator}

    def after_step(self, step: int, momentum: float) -> None:
        ema_update(self.teacher, self.model.resampler, momentum)

    def teacher_state(self) -> dict[str, Tensor]:
        carried = {k: v for k, v in self.teacher_tensors.items() if not k.startswith("resampler.")}
        return {**carried, **prefixed("resampler", self.teacher)}

    def extra_state(self) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        for name, module in self.objective.stage_modules().items():
            out.update(prefixed(name, module))
        return out

    def load_state(self, teacher: dict[str, Tensor], extra: dict[str, Tensor]) -> None:
        super().load_state(teacher, extra)
        own = unprefixed("resampler", teacher)
        if own:
            self.teacher.load_state_dict(own)
        self.objective.load_stage_modules(extra)
