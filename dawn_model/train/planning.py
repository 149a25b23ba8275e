"""What the planner's training steps share (the stage-2 auxiliary planner and stage 4): targets in the
normalised trajectory space, one denoising step, the anchor assignment of the ground truth, and the
planning loss of a step's output."""

from __future__ import annotations

import torch
from torch import Tensor

from dawn_model.dawn import DAWN, ActionState
from dawn_model.losses import assign_modes, planning_loss, valid_poses
from dawn_model.modules.action_head import ActionHead
from dawn_model.modules.denoiser import ActionDenoiser

Planner = tuple[ActionDenoiser, ActionHead]


def noise_like(shape: tuple[int, ...], device: torch.device, generator: torch.Generator | None) -> Tensor:
    source = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=source, dtype=torch.float32).to(device)


class PlanningTargets:
    """The ground truth of a batch, once: valid poses, normalised poses and the anchor assignment."""

    def __init__(self, model: DAWN, trajectory: Tensor, mask: Tensor | None) -> None:
        self.model = model
        self.trajectory = trajectory  # (B, H, 3) metres, NaN where missing
        self.valid = valid_poses(trajectory, mask)  # (B, H)
        x0 = model.normalizer.normalize(torch.nan_to_num(trajectory.float()))
        self.x0 = torch.where(self.valid.unsqueeze(-1), x0, torch.zeros_like(x0))  # missing -> the mean
        self.assigned = self._anchor_assignment()

    def _anchor_assignment(self) -> Tensor | None:
        """Mode whose anchor is nearest to each ground truth (B,) long; None without anchors."""
        if not self.model.cfg.denoiser.anchors:
            return None
        anchors = self.model.anchors.unsqueeze(0).expand(self.trajectory.shape[0], -1, -1, -1)
        return assign_modes(anchors, torch.nan_to_num(self.trajectory.to(anchors.dtype)), self.valid)

    def loss(self, poses: Tensor, logits: Tensor) -> dict[str, Tensor]:
        """Planning loss of normalised predictions (B, M, H, 3) and logits (B, M)."""
        m = self.model
        return planning_loss(
            m.normalizer.denormalize(poses),
            logits,
            self.trajectory,
            m.cfg.loss,
            m.cfg.trajectory.dt,
            self.valid,
            self.assigned,
            m.normalizer.std,
        )

    def nearest_mode(self, hypothesis: ActionState) -> Tensor:
        """(B,) the mode of a hypothesis closest to the driven trajectory."""
        traj = self.model.normalizer.denormalize(hypothesis.trajectory)
        return assign_modes(traj, self.trajectory.nan_to_num(), self.valid)


def denoise_step(
    model: DAWN,
    planner: Planner,
    c: Tensor,
    kv: list[tuple[Tensor, Tensor]],
    x0: Tensor,
    role: int,
    hypothesis: Tensor | None,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor]:
    """One training denoising step at a random timestep: predicted x0 (B, M, H, 3) and logits (B, M).

    Every mode is noised from the ground truth x0 (B, H, 3), or with anchors (or a hypothesis to start
    from) from its own prior, as the solve at inference starts."""
    denoiser, head = planner
    b = x0.shape[0]
    t = model.diffusion.sample_timesteps(b, x0.device, generator)
    noise = noise_like((b, denoiser.modes, *x0.shape[1:]), x0.device, generator)
    prior = model.mode_prior(b, hypothesis)
    start = x0.unsqueeze(1).expand_as(noise) if prior is None else prior.to(noise.dtype)
    x_t = model.diffusion.add_noise(start, noise, t)
    return head(denoiser(x_t, t, c, kv, role, hypothesis))
