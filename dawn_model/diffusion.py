"""Trajectory diffusion: the training noise schedule and the DPM-Solver++ sampler.

The schedule is the discrete variance-preserving one of DDPM (``train_timesteps`` betas, linear, scaled
linear or Glide's cosine). Sampling is multistep DPM-Solver++ (data-prediction form, second order with a
first-order first and last step, final sigma zero): the same arithmetic as diffusers'
``DPMSolverMultistepScheduler`` with ``algorithm_type="dpmsolver++"``, ``solver_type="midpoint"``,
``lower_order_final=True`` and ``final_sigmas_type="zero"``, which a test checks step by step. It is
written out here, stateless and batched, so that one model call per step serves every mode and sample.

Truncation (``truncation < 1``) keeps only the low-noise start of the schedule, as truncated-diffusion
planners do: training timesteps are drawn below ``truncation * train_timesteps``, the inference steps are
spaced over that range, and a solve starts from a prior (the mode anchors) noised to its first step instead
of from pure noise.

A ``Diffusion`` samples in ``sample_steps`` steps unless built with another step count: refinement solves
that start from the previous hypothesis use ``refine_steps`` (``DiffusionConfig.refinement_steps``), on
the same schedule and truncation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from dawn_model.config import DiffusionConfig

ModelFn = Callable[[Tensor, Tensor], Tensor]  # (x_t, integer timestep (scalar tensor)) -> model output


def make_betas(cfg: DiffusionConfig) -> Tensor:
    """(train_timesteps,) float32 betas."""
    n = cfg.train_timesteps
    if cfg.beta_schedule == "linear":
        return torch.linspace(cfg.beta_start, cfg.beta_end, n, dtype=torch.float32, device="cpu")
    if cfg.beta_schedule == "scaled_linear":
        start, end = cfg.beta_start**0.5, cfg.beta_end**0.5
        return torch.linspace(start, end, n, dtype=torch.float32, device="cpu") ** 2

    # Glide cosine: alpha_bar(t) = cos^2((t + 0.008) / 1.008 * pi / 2), betas capped at 0.999
    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)]
    return torch.tensor(betas, dtype=torch.float32, device="cpu")


class Diffusion:
    """Noise schedule for training and the DPM-Solver++ sampler for inference.

    The schedule tables always live on the CPU (they are tiny and also needed when a model is built on
    the meta device); they are moved to the data's device where they meet it.
    """

    def __init__(
        self,
        cfg: DiffusionConfig,
        prediction: Literal["sample", "epsilon"] = "sample",
        steps: int | None = None,
    ) -> None:
        """steps: solver steps per sample (model calls); ``cfg.sample_steps`` when None."""
        self.cfg = cfg
        self.prediction = prediction
        self.steps = cfg.sample_steps if steps is None else steps
        if not 1 <= self.steps <= cfg.active_timesteps:
            raise ValueError(
                f"{self.steps} solver steps: need 1 to {cfg.active_timesteps}, the timesteps in use"
            )
        self.alphas_cumprod = torch.cumprod(1.0 - make_betas(cfg), dim=0)  # (T,) float32
        self.timesteps = self._inference_timesteps(self.steps)  # (steps,) int64, descending
        sigmas = ((1 - self.alphas_cumprod) / self.alphas_cumprod) ** 0.5
        # sigma of each inference step, then 0 for the clean end point
        self.sigmas = torch.cat((sigmas[self.timesteps], torch.zeros(1, device="cpu"))).to(torch.float32)
        # the solver's scalars depend on the schedule only: worked out once, not at every solve
        self._coefficients = [self._step_coefficients(i) for i in range(self.steps)]

    # training ---------------------------------------------------------------------------------------
    def sample_timesteps(
        self, batch: int, device: torch.device, generator: torch.Generator | None = None
    ) -> Tensor:
        """Uniform training timesteps (batch,) int64 in [0, active_timesteps) (all of them untruncated)."""
        source = generator.device if generator is not None else device
        t = torch.randint(0, self.cfg.active_timesteps, (batch,), generator=generator, device=source)
        return t.to(device)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """q(x_t | x_0): sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, with t (B,) broadcast over x0 (B, ...)."""
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        abar = abar.view(-1, *([1] * (x0.ndim - 1)))
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def target(self, x0: Tensor, noise: Tensor) -> Tensor:
        """What the model is trained to output: the clean sample or the noise."""
        return x0 if self.prediction == "sample" else noise

    # sampling ---------------------------------------------------------------------------------------
    def initial(self, noise: Tensor, prior: Tensor | None = None) -> Tensor:
        """The sample a solve starts from: pure noise, or a prior noised to the first inference step."""
        if prior is None:
            return noise
        t = self.timesteps[:1].to(prior.device).expand(prior.shape[0])
        return self.add_noise(prior.to(noise.dtype), noise, t)

    def _inference_timesteps(self, steps: int) -> Tensor:
        n = self.cfg.active_timesteps
        if self.cfg.timestep_spacing == "linspace":
            ts = np.linspace(0, n - 1, steps + 1).round()[::-1][:-1]
        elif self.cfg.timestep_spacing == "leading":
            ts = (np.arange(0, steps + 1) * (n // (steps + 1))).round()[::-1][:-1]
        else:  # trailing
            ts = np.arange(n, 0, -n / steps).round() - 1
        return torch.from_numpy(ts.copy().astype(np.int64))

    @staticmethod
    def _alpha_sigma(sigma: Tensor) -> tuple[Tensor, Tensor]:
        alpha = 1 / (sigma**2 + 1) ** 0.5
        return alpha, sigma * alpha

    def to_x0(self, output: Tensor, x: Tensor, step: int) -> Tensor:
        """Model output at inference step `step` -> predicted clean sample."""
        if self.prediction == "sample":
            return output
        alpha, sigma = self._alpha_sigma(self.sigmas[step])
        return (x - sigma * output) / alpha

    def _step_coefficients(self, i: int) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """The scalars of solver step i (0-d float32): x_next = a x - b x0 [- c (1 / r0) (x0 - x0_prev)],
        as (a, b, 1 / r0, c); the last two are None for a first-order step."""
        alpha_t, sigma_t = self._alpha_sigma(self.sigmas[i + 1])
        alpha_s0, sigma_s0 = self._alpha_sigma(self.sigmas[i])
        lam_t = torch.log(alpha_t) - torch.log(sigma_t)
        lam_s0 = torch.log(alpha_s0) - torch.log(sigma_s0)
        h = lam_t - lam_s0
        a, b = sigma_t / sigma_s0, alpha_t * (torch.exp(-h) - 1.0)
        if self.cfg.solver_order == 1 or i == 0 or i == len(self.timesteps) - 1:
            return a, b, None, None
        alpha_s1, sigma_s1 = self._alpha_sigma(self.sigmas[i - 1])
        lam_s1 = torch.log(alpha_s1) - torch.log(sigma_s1)
        r0 = (lam_s0 - lam_s1) / h
        return a, b, 1.0 / r0, 0.5 * b

    def sample(self, model_fn: ModelFn, x_T: Tensor) -> Tensor:
        """Solve from noise x_T in ``steps`` model calls; returns the clean sample (x_T's dtype)."""
        x = x_T.to(torch.float32)
        previous: Tensor | None = None
        for i, t in enumerate(self.timesteps):
            x0 = self.to_x0(model_fn(x.to(x_T.dtype), t), x, i).to(torch.float32)
            a, b, inv_r0, c = self._coefficients[i]
            if inv_r0 is None or previous is None:  # first order
                x = a * x - b * x0
            else:
                x = a * x - b * x0 - c * (inv_r0 * (x0 - previous))
            previous = x0
        return x.to(x_T.dtype)
