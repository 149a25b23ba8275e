"""Training objectives: planning (classification + regression + velocity + yaw), world and reconstruction.

Winner-take-all mode assignment: of the M predicted trajectories, the *winner* is the one with the
smallest mean planar (x, y) L2 distance to the ground truth over the valid poses, measured in metres on
detached predictions. The mode logits are trained with cross-entropy towards the winner, and the
regression, velocity and yaw terms apply to the winner only, so the modes are free to spread over
different plausible futures instead of collapsing onto their mean. With mode anchors the assignment is
given instead (the mode whose anchor is nearest to the ground truth), so each mode keeps its maneuver and the
classifier a target it can learn from the inputs.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from dawn_model.config import LossConfig
from dawn_model.trajectory import velocities, wrap_angle

Distance = Literal["l1", "mse", "smooth_l1"]


def distance(a: Tensor, b: Tensor, kind: Distance) -> Tensor:
    """Elementwise distance, same shape as the inputs."""
    if kind == "l1":
        return (a - b).abs()
    if kind == "mse":
        return (a - b) ** 2
    return F.smooth_l1_loss(a, b, reduction="none")


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def valid_poses(gt: Tensor, mask: Tensor | None) -> Tensor:
    """(B, H) bool: poses that exist and are finite."""
    valid = torch.isfinite(gt).all(-1)
    return valid if mask is None else valid & mask.bool()


def assign_modes(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """Winner mode per sample (B,) long: pred (B, M, H, 3) and gt (B, H, 3) in metres, mask (B, H)."""
    err = (pred[..., :2] - gt.unsqueeze(1)[..., :2]).norm(dim=-1)  # (B, M, H)
    w = mask.unsqueeze(1).to(err.dtype)
    mean_err = (err * w).sum(-1) / w.sum(-1).clamp_min(1.0)  # (B, M)
    return mean_err.argmin(dim=1)


def planning_loss(
    pred: Tensor,
    logits: Tensor,
    gt: Tensor,
    cfg: LossConfig,
    dt: float,
    mask: Tensor | None = None,
    winner: Tensor | None = None,
    pose_std: Tensor | None = None,
) -> dict[str, Tensor]:
    """pred (B, M, H, 3) metres, logits (B, M), gt (B, H, 3) metres (NaN where missing), mask (B, H).

    winner (B,): the mode to train towards the ground truth; None assigns it winner-take-all.
    pose_std (H, 3): with ``cfg.regression_units = "normaliser"``, the per-pose scales the regression
    term's x / y errors are divided by.

    Returns ``total`` and its terms ``classification``, ``regression``, ``velocity``, ``yaw`` (unweighted)
    plus ``winner`` (B,) and ``l2`` (mean planar error of the winner, metres, for logging).
    """
    valid = valid_poses(gt, mask)  # (B, H)
    gt = torch.where(valid.unsqueeze(-1), gt, torch.zeros_like(gt))
    if winner is None:
        winner = assign_modes(pred.detach(), gt, valid)
    best = pred[torch.arange(pred.shape[0], device=pred.device), winner]  # (B, H, 3)
    cls = F.cross_entropy(logits.float(), winner)
    reg_err = distance(best[..., :2], gt[..., :2], "l1")  # (B, H, 2) metres
    if cfg.regression_units == "normaliser":
        if pose_std is None:
            raise ValueError("regression_units = 'normaliser' needs the normaliser's per-pose std")
        reg_err = reg_err / pose_std[..., :2].to(reg_err.dtype)
    reg = masked_mean(reg_err.sum(-1), valid)
    # a velocity needs both ends: the previous pose (the anchor for the first) and this one
    prev_valid = torch.cat((torch.ones_like(valid[:, :1]), valid[:, :-1]), dim=1)
    vel_err = distance(velocities(best, dt), velocities(gt, dt), "l1").sum(-1)  # (B, H)
    vel = masked_mean(vel_err, valid & prev_valid)
    yaw = masked_mean(wrap_angle(best[..., 2] - gt[..., 2]).abs(), valid)
    total = cfg.classification * cls + cfg.regression * reg + cfg.velocity * vel + cfg.yaw * yaw
    l2 = masked_mean((best[..., :2] - gt[..., :2]).norm(dim=-1), valid)
    return {
        "total": total,
        "classification": cls,
        "regression": reg,
        "velocity": vel,
        "yaw": yaw,
        "winner": winner,
        "l2": l2.detach(),
    }


def world_loss(pred: Tensor, target: Tensor, kind: Distance = "l1") -> Tensor:
    """d(z_fut, z_target): mean distance between predicted and target latents of the same shape."""
    if pred.shape != target.shape:
        raise ValueError(f"world loss needs equal shapes, got {tuple(pred.shape)} and {tuple(target.shape)}")
    return distance(pred.float(), target.float(), kind).mean()


def reconstruction_loss(pred: Tensor, target: Tensor, kind: Distance = "mse") -> Tensor:
    """Resampler auto-encoding loss between reconstructed and original dense tokens."""
    if pred.shape != target.shape:
        raise ValueError(
            f"reconstruction needs equal shapes, got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    return distance(pred.float(), target.float(), kind).mean()
