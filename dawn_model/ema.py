"""Exponential-moving-average teachers (V-JEPA 2 target encoder, resampler teacher).

The teacher is a frozen deep copy of the student whose parameters follow
``teacher = m * teacher + (1 - m) * student`` after every optimiser step, with the momentum ``m`` rising
linearly from 0.996 to 0.999 over training (docs/architecture.md, "Training stages and schedules").
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def make_teacher(module: nn.Module) -> nn.Module:
    """Frozen deep copy of ``module``: no parameter requires grad, and it starts in eval mode."""
    teacher = copy.deepcopy(module)
    teacher.requires_grad_(False)
    return teacher.eval()


@torch.no_grad()
def ema_update(teacher: nn.Module, student: nn.Module, momentum: float) -> None:
    """In place: ``teacher_p = momentum * teacher_p + (1 - momentum) * student_p`` for every parameter.

    Floating-point buffers are copied from the student (there is nothing to average in running statistics
    the teacher never updates itself); integer buffers are left alone. Raises ``ValueError`` if the two
    modules do not have the same parameter names and shapes.
    """
    if not 0.0 <= momentum <= 1.0:
        raise ValueError(f"EMA momentum must lie in [0, 1], got {momentum}")
    t_params = dict(teacher.named_parameters())
    s_params = dict(student.named_parameters())
    if t_params.keys() != s_params.keys():
        diff = sorted(set(t_params) ^ set(s_params))
        raise ValueError(f"teacher and student parameters differ: {diff[:10]}")
    names = list(t_params)
    for name in names:
        if t_params[name].shape != s_params[name].shape:
            shapes = f"{tuple(t_params[name].shape)} vs {tuple(s_params[name].shape)}"
            raise ValueError(f"shape of {name} differs between teacher and student: {shapes}")
    if names:
        t_list = [t_params[n] for n in names]
        s_list = [s_params[n].detach().to(t_params[n].dtype) for n in names]
        # lerp_(s, w) computes t + w * (s - t) = (1 - w) * t + w * s with w = 1 - momentum
        torch._foreach_lerp_(t_list, s_list, 1.0 - momentum)
    t_buffers = dict(teacher.named_buffers())
    for name, buf in student.named_buffers():
        if name in t_buffers and buf.is_floating_point():
            t_buffers[name].copy_(buf)


def momentum_schedule(step: int, total: int, start: float = 0.996, end: float = 0.999) -> float:
    """EMA momentum at ``step`` of ``total``: linear from ``start`` to ``end``, held at ``end`` afterwards."""
    if total <= 0:
        return end
    frac = min(max(step / total, 0.0), 1.0)
    return start + (end - start) * frac
