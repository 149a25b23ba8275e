"""Stage 4: joint world-action training (the paper's Algorithm "DAWN Training", stage 4).

The predictor starts from the stage-3 checkpoint (``--init``); the action denoiser and head are attached
and trained with it. Objective (``JointObjective``), by the model's [model.interaction]:

* interactive (the seed's DAWN): the denoiser makes a proposal from the context z, then R rounds each roll
  the world out under the current hypothesis and refine the action on that rollout. The proposal and every
  round are each trained as one denoising step at a random timestep (noised ground truth -> clean
  trajectory; with anchors: noised anchors -> the ground truth for the mode whose anchor is nearest to it,
  which is also the classification target, as in truncated-diffusion planners). The hypothesis a_r passed
  on to the next round is, per ``train_hypotheses``, a no-grad solve exactly as at inference ("solver", the
  seed's a_r = G(...)) or that step's detached prediction ("one_step", cheaper). Each round's rollout
  z_fut^(r) = P(z, c, a_r) keeps its gradient, so the planning loss of the refinement also trains the
  predictor, and the world loss compares to z_target the rollout of the mode closest to the ground truth
  (the maneuver that was actually driven). Without world -> action the refinement reads the context z
  (the rollouts are still trained by the world loss); without action -> world every round rolls out the
  same action-free world.
* proposal only (train_rounds = 0, or no resampler: the denoiser then reads the dense encoder tokens): the
  proposal's denoising step and its planning loss; there is no predictor.
* one rollout then one plan (interactive = false): the world is rolled out once from the context with no
  action, and one plan is trained on that rollout (world loss + planning loss); no proposal, no
  refinement.

The loss is the world loss plus the mean planning loss of every trained plan. Trained: predictor (when
the model has one), denoiser, action head and condition encoder; encoder and resampler are frozen. The
trajectory normaliser (and the mode anchors) are fitted to the task data's future poses at the start.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dawn_data.errors import DawnDataError
from dawn_model.config import ModelConfig, PipelineConfig
from dawn_model.dawn import DAWN, ActionState
from dawn_model.losses import world_loss
from dawn_model.modules.denoiser import PROPOSAL
from dawn_model.train.latent_stage import LatentStageTask
from dawn_model.train.lineage import freeze_all_but
from dawn_model.train.planning import PlanningTargets, denoise_step


class JointObjective(nn.Module):
    """forward(z, ego_status, command, trajectory, z_target, mask, generator) -> the stage-4 losses.

    z (B, Nz, D) cached student context, trajectory (B, H, 3) metres (NaN / mask for missing poses),
    z_target (B, F >= T_w steps, Nz, D) teacher latents of the future frames (unused without a predictor).
    """

    def __init__(self, model: DAWN) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        z: Tensor,
        ego_status: Tensor,
        command: Tensor,
        trajectory: Tensor,
        z_target: Tensor | None = None,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        m = self.model
        icfg = m.cfg.interaction
        steps = m.cfg.rollout_steps if icfg.uses_predictor else 0
        if steps and (z_target is None or steps > z_target.shape[1]):
            have = 0 if z_target is None else z_target.shape[1]
            raise ValueError(f"the rollout horizon needs {steps} future latents, z_target has {have}")
        b = _Batch(z, m.conditioning(ego_status, command), PlanningTargets(m, trajectory, mask), z_target)
        if not icfg.interactive:
            plans, worlds = self._predict_then_plan(b, steps, generator)
        else:
            plans, worlds = self._interactive(b, steps, generator)
        planning = torch.stack([t["total"] for t in plans]).mean()
        world = torch.stack(worlds).mean() if worlds else planning.new_zeros(())
        out = {
            "total": planning + m.cfg.loss.world * world,
            "planning": planning,
            "world": world,
            "proposal_l2": plans[0]["l2"],
            "l2": plans[-1]["l2"],
        }
        for key in ("classification", "regression", "velocity", "yaw"):
            out[key] = torch.stack([t[key] for t in plans]).mean()
        return out

    def _step(self, b: _Batch, memory: Tensor, role: int, hypothesis: Tensor | None, generator):
        m = self.model
        kv = m.denoiser.project_memory(memory)
        return denoise_step(m, (m.denoiser, m.action_head), b.c, kv, b.gt.x0, role, hypothesis, generator)

    def _world(self, b: _Batch, z_fut: Tensor, hypothesis: ActionState | None) -> Tensor:
        if z_fut.ndim == 5:  # one world per mode: supervise the mode nearest the driven trajectory
            nearest = b.gt.nearest_mode(hypothesis)
            z_fut = z_fut[torch.arange(z_fut.shape[0], device=z_fut.device), nearest]
        return world_loss(z_fut, b.z_target[:, : z_fut.shape[1]], self.model.cfg.loss.world_distance)

    def _predict_then_plan(self, b: _Batch, steps: int, generator) -> tuple[list, list]:
        m = self.model
        z_fut = m.rollout(b.z, b.c, None, steps)
        poses, logits = self._step(b, m.denoiser.memory(b.c, future=z_fut), PROPOSAL, None, generator)
        return [b.gt.loss(poses, logits)], [self._world(b, z_fut, None)]

    def _interactive(self, b: _Batch, steps: int, generator) -> tuple[list, list]:
        m = self.model
        icfg = m.cfg.interaction
        context = m.denoiser.memory(b.c, context=b.z)

        def next_hypothesis(poses, logits, memory, role, prev) -> ActionState:
            if icfg.train_hypotheses == "one_step":
                return ActionState(poses.detach().float(), logits.detach().float())
            with torch.no_grad():
                return m.solve(b.c, memory.detach(), role, prev, generator)

        poses, logits = self._step(b, context, PROPOSAL, None, generator)
        plans, worlds = [b.gt.loss(poses, logits)], []
        rounds = icfg.train_rounds if icfg.refines else 0
        if rounds:
            hypothesis = next_hypothesis(poses, logits, context, PROPOSAL, None)
        passive = None  # without action -> world: one action-free world serves every round
        for r in range(rounds):
            if icfg.action_to_world:
                z_fut = m.rollout(b.z, b.c, hypothesis, steps, icfg.rollout_modes)
                worlds.append(self._world(b, z_fut, hypothesis))
            else:
                if passive is None:
                    passive = m.rollout(b.z, b.c, None, steps)
                    worlds.append(self._world(b, passive, None))
                z_fut = passive
            memory = m.denoiser.memory(b.c, future=z_fut) if icfg.world_to_action else context
            poses, logits = self._step(b, memory, r, hypothesis.trajectory, generator)
            plans.append(b.gt.loss(poses, logits))
            if r + 1 < rounds:  # the last round's hypothesis would feed nothing
                hypothesis = next_hypothesis(poses, logits, memory, r, hypothesis.trajectory)
        return plans, worlds


@dataclass
class _Batch:
    z: Tensor  # (B, Nz, D) context
    c: Tensor  # (B, Nc, cond_dim) condition tokens
    gt: PlanningTargets
    z_target: Tensor | None  # (B, F, Nz, D)


class Stage4Task(LatentStageTask):
    stage = 4
    inherits = ("encoder", "resampler", "conditioning", "predictor")

    @staticmethod
    def trains(cfg: ModelConfig) -> tuple[str, ...]:
        shared = ("denoiser", "action_head", "conditioning")
        return ("predictor", *shared) if cfg.interaction.uses_predictor else shared

    @staticmethod
    def parent_stage(cfg: ModelConfig) -> int:
        """The earliest stage whose checkpoint holds every module this model inherits trained."""
        if cfg.interaction.uses_predictor:
            return 3
        return 2 if cfg.resampler.enabled else 0

    def __init__(
        self,
        pipeline: PipelineConfig,
        data: str | Path | None = None,
        cache: str | Path | None = None,
        init: str | Path | None = None,
        **kwargs: Any,
    ) -> None:
        if init is None:
            need = self.parent_stage(pipeline.model)
            raise DawnDataError(None, f"stage 4 starts from a stage-{need} checkpoint: pass --init RUN")
        mcfg = pipeline.model
        # what the planner reads: resampler latents (and the targets when there is a rollout), or the
        # dense encoder tokens of an encoder-level cache when there is no resampler
        if not mcfg.resampler.enabled:
            self.level, self.arrays = "encoder", ("dense",)
        else:
            self.level = "resampler"
            self.arrays = ("z", "z_target") if mcfg.interaction.uses_predictor else ("z",)
        super().__init__(pipeline, data=data, cache=cache, init=init, **kwargs)
        m = self.model
        self.fit_normalizer()
        self.train_module = JointObjective(m)
        freeze_all_but(m, [getattr(m, n) for n in self.trains(mcfg)])

    def check_parent(self) -> None:
        """The parent holds the trained modules this model inherits, learnt on the latents this cache
        holds (the cache was built from the parent, or the parent trained on the cache)."""
        stage = self.parent.state.get("stage")
        need = self.parent_stage(self.pipeline.model)
        if not isinstance(stage, int) or stage < need:
            raise DawnDataError(
                self.parent.path, f"is a stage-{stage} checkpoint; stage 4 starts from stage {need}"
            )
        if self.cache is None or self.parent.sha256 == self.cache.checkpoint_sha256:
            return
        latents = (self.parent.state.get("lineage") or {}).get("latents") or {}
        trained_on = str(latents.get("checkpoint_sha256"))
        if trained_on != self.cache.checkpoint_sha256:
            what = "its predictor" if need == 3 else "its modules"
            raise DawnDataError(
                self.parent.path,
                f"trained {what} on latents of checkpoint {trained_on[:12]}, "
                f"but the cache {self.cache.path} holds latents of {self.cache.checkpoint_sha256[:12]}",
            )

    def forward_inputs(
        self, batch: dict[str, Tensor], latents: dict[str, Tensor], generator: torch.Generator
    ) -> dict[str, Any]:
        z = latents["dense"] if "dense" in self.arrays else latents["z"]
        return {"z": z, "z_target": latents.get("z_target"), **batch, "generator": generator}
