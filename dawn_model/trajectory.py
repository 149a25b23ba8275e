"""Ego trajectories: normalisation for the diffusion space and finite-difference kinematics.

A trajectory is ``(..., H, 3)``: H future poses ``(x, y, yaw)`` in the anchor frame's ego coordinates
(x forward, y left, metres; yaw counter-clockwise, radians), one every ``dt`` seconds. The anchor pose
itself is the origin ``(0, 0, 0)`` and is not stored.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def wrap_angle(angle: Tensor) -> Tensor:
    """Map angles to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def with_origin(traj: Tensor) -> Tensor:
    """Prepend the anchor pose (0, 0, 0): (..., H, 3) -> (..., H+1, 3)."""
    origin = traj.new_zeros((*traj.shape[:-2], 1, traj.shape[-1]))
    return torch.cat((origin, traj), dim=-2)


def velocities(traj: Tensor, dt: float) -> Tensor:
    """Planar velocity between consecutive poses, the first from the anchor: (..., H, 3) -> (..., H, 2)."""
    xy = with_origin(traj)[..., :2]
    return (xy[..., 1:, :] - xy[..., :-1, :]) / dt


class TrajectoryNormalizer(nn.Module):
    """Per-pose affine map between metres / radians and the unit-scale space the diffusion runs in.

    ``mean`` and ``std`` are buffers (H, 3), saved with the model weights so that a checkpoint carries the
    statistics it was trained with. They start from the configured per-channel values and ``fit``
    replaces them with per-pose statistics of a training set (far poses spread more than near ones).
    """

    def __init__(self, poses: int, mean: list[float], std: list[float]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).expand(poses, 3).clone())
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).expand(poses, 3).clone())

    def normalize(self, traj: Tensor) -> Tensor:
        """(..., H, 3) metres -> (..., H, 3) normalised."""
        return (traj - self.mean.to(traj.dtype)) / self.std.to(traj.dtype)

    def denormalize(self, traj: Tensor) -> Tensor:
        """(..., H, 3) normalised -> (..., H, 3) metres."""
        return traj * self.std.to(traj.dtype) + self.mean.to(traj.dtype)

    @torch.no_grad()
    def fit(self, trajs: Tensor, mask: Tensor | None = None, min_std: float = 1e-2) -> None:
        """Set per-pose mean / std from training trajectories (N, H, 3); mask (N, H) marks valid poses."""
        if trajs.ndim != 3 or trajs.shape[1:] != self.mean.shape:
            raise ValueError(f"expected trajectories (N, {self.mean.shape[0]}, 3), got {tuple(trajs.shape)}")
        trajs = trajs.to(torch.float64)
        valid = torch.isfinite(trajs).all(-1)
        if mask is not None:
            valid = valid & mask.bool()
        w = valid.to(torch.float64).unsqueeze(-1)  # (N, H, 1)
        count = w.sum(0)  # (H, 1)
        if (count < 2).any():
            raise ValueError("every pose needs at least two valid samples to fit the normaliser")
        x = torch.where(valid.unsqueeze(-1), trajs, torch.zeros_like(trajs))
        mean = (x * w).sum(0) / count
        var = (((x - mean) ** 2) * w).sum(0) / (count - 1)
        self.mean.copy_(mean.to(self.mean.dtype))
        self.std.copy_(var.sqrt().clamp_min(min_std).to(self.std.dtype))


@torch.no_grad()
def kmeans_anchors(trajs: Tensor, k: int, iterations: int = 100, seed: int = 0) -> Tensor:
    """k anchor trajectories (k, H, 3): k-means centres of the complete training futures (N, H, 3).

    Distances are planar (x, y) over all poses, in metres; a centre's yaw is the circular mean of its
    members'. Initialisation is k-means++ from a fixed seed, so the anchors of a training set are
    reproducible; with fewer distinct trajectories than k, centres repeat. Centres are ordered by their
    final pose (forward distance, then lateral offset).
    """
    if trajs.ndim != 3 or trajs.shape[-1] != 3:
        raise ValueError(f"expected trajectories (N, H, 3), got {tuple(trajs.shape)}")
    complete = trajs[torch.isfinite(trajs).all(dim=(1, 2))].to(torch.float64)
    if len(complete) == 0:
        raise ValueError("no complete trajectory to place mode anchors on")
    x = complete[..., :2].flatten(1)  # (N, 2H)
    gen = torch.Generator().manual_seed(seed)
    centres = [x[torch.randint(len(x), (1,), generator=gen)].squeeze(0)]
    for _ in range(1, k):
        d2 = torch.cdist(x, torch.stack(centres)).min(dim=1).values ** 2
        pick = torch.multinomial(d2 / d2.sum(), 1, generator=gen) if d2.sum() > 0 else torch.zeros(1).long()
        centres.append(x[pick.squeeze(0)])
    c = torch.stack(centres)  # (k, 2H)
    assign = torch.cdist(x, c).argmin(dim=1)
    for _ in range(iterations):
        for j in range(k):
            members = assign == j
            if members.any():  # an empty cluster keeps its centre
                c[j] = x[members].mean(0)
        new = torch.cdist(x, c).argmin(dim=1)
        if torch.equal(new, assign):
            break
        assign = new
    yaw = torch.zeros(k, trajs.shape[1], dtype=torch.float64)
    nearest = torch.cdist(c, x).argmin(dim=1)  # an empty cluster's centre is a trajectory: take its yaw
    for j in range(k):
        members = complete[assign == j, :, 2] if (assign == j).any() else complete[nearest[j], None, :, 2]
        yaw[j] = torch.atan2(members.sin().mean(0), members.cos().mean(0))
    anchors = torch.cat((c.unflatten(1, (trajs.shape[1], 2)), yaw.unsqueeze(-1)), dim=-1)  # (k, H, 3)
    order = sorted(range(k), key=lambda j: (float(anchors[j, -1, 0]), float(anchors[j, -1, 1])))
    return anchors[order].to(trajs.dtype)
