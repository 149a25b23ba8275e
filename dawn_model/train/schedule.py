"""Optimisation schedules: learning-rate warm-up then cosine, weight decay, EMA momentum.

The learning rate rises linearly from ``lr_start`` (5e-5) to the peak ``lr`` (1e-4) over the warm-up epochs,
then follows a half cosine down to ``lr_final`` at the last step. Weight decay (0.04) is constant and
applies to the weight matrices of linear and convolution layers only: biases, norms, embeddings and learned
tokens are not pulled towards zero. The EMA momentum of the teachers rises linearly from ``ema_start``
(0.996) to ``ema_end`` (0.999) over the run. Everything is a pure function of the global step, so a resumed
run continues on the same curve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from dawn_model.config import StageConfig
from dawn_model.ema import momentum_schedule


@dataclass(frozen=True)
class Schedule:
    total_steps: int
    warmup_steps: int
    lr_start: float
    lr_peak: float
    lr_final: float
    weight_decay: float
    ema_start: float
    ema_end: float

    @classmethod
    def from_stage(cls, cfg: StageConfig, steps_per_epoch: int) -> Schedule:
        total = cfg.epochs * steps_per_epoch
        warmup = min(total, round(cfg.warmup_epochs * steps_per_epoch))
        return cls(
            total_steps=total,
            warmup_steps=warmup,
            lr_start=cfg.lr_start,
            lr_peak=cfg.lr,
            lr_final=cfg.lr_final,
            weight_decay=cfg.weight_decay,
            ema_start=cfg.ema_start,
            ema_end=cfg.ema_end,
        )

    def lr(self, step: int) -> float:
        """Learning rate of the optimiser step taken at ``step`` (0-based)."""
        if step < self.warmup_steps:
            return self.lr_start + (self.lr_peak - self.lr_start) * step / self.warmup_steps
        decay_steps = self.total_steps - self.warmup_steps
        if decay_steps <= 1:
            return self.lr_peak
        progress = min(1.0, (step - self.warmup_steps) / (decay_steps - 1))
        return self.lr_final + 0.5 * (self.lr_peak - self.lr_final) * (1.0 + math.cos(math.pi * progress))

    def momentum(self, step: int) -> float:
        """EMA momentum applied after the optimiser step taken at ``step``."""
        return momentum_schedule(step, max(1, self.total_steps - 1), self.ema_start, self.ema_end)


DECAYED_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: weight matrices of linear / conv layers decay, every other trainable tensor does not."""
    decay_ids: set[int] = set()
    for module in model.modules():
        if isinstance(module, DECAYED_MODULES) and module.weight.requires_grad:
            decay_ids.add(id(module.weight))
    decay, no_decay = [], []
    seen: set[int] = set()
    for p in model.parameters():
        if not p.requires_grad or id(p) in seen:
            continue
        seen.add(id(p))
        (decay if id(p) in decay_ids else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]


def make_optimizer(model: nn.Module, schedule: Schedule) -> torch.optim.AdamW:
    groups = param_groups(model, schedule.weight_decay)
    return torch.optim.AdamW(groups, lr=schedule.lr(0), betas=(0.9, 0.999), eps=1e-8)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr
