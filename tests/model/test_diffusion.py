"""DPM-Solver++ parity with diffusers' DPMSolverMultistepScheduler, the noise schedule, normalisation."""

from __future__ import annotations

import pytest
import torch
from diffusers import DDPMScheduler, DPMSolverMultistepScheduler

from dawn_model.config import DiffusionConfig
from dawn_model.diffusion import Diffusion
from dawn_model.trajectory import TrajectoryNormalizer, velocities, wrap_angle


def _model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    # a smooth, input- and time-dependent stand-in for a trained network
    return torch.tanh(0.7 * x + t.float() / 1000) * 0.5 + 0.1 * x.flip(-1)


@pytest.mark.parametrize("schedule", ["squaredcos_cap_v2", "linear", "scaled_linear"])
@pytest.mark.parametrize("spacing", ["linspace", "leading", "trailing"])
@pytest.mark.parametrize("prediction", ["sample", "epsilon"])
@pytest.mark.parametrize("steps", [1, 5, 10])
def test_solver_matches_diffusers(schedule: str, spacing: str, prediction: str, steps: int) -> None:
    cfg = DiffusionConfig(beta_schedule=schedule, timestep_spacing=spacing, sample_steps=steps)
    ours = Diffusion(cfg, prediction=prediction)
    ref = DPMSolverMultistepScheduler(
        num_train_timesteps=cfg.train_timesteps,
        beta_schedule=schedule,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        prediction_type=prediction,
        timestep_spacing=spacing,
        algorithm_type="dpmsolver++",
        solver_order=2,
    )
    ref.set_timesteps(steps)
    assert torch.equal(ours.timesteps, ref.timesteps)
    x_T = torch.randn(2, 6, 8, 3, generator=torch.Generator().manual_seed(0))
    x = x_T.clone()
    for t in ref.timesteps:
        x = ref.step(_model(x, t), t, x).prev_sample
    torch.testing.assert_close(ours.sample(_model, x_T), x, atol=1e-6, rtol=1e-6)


def test_paper_sampler_has_five_steps_from_pure_noise() -> None:
    d = Diffusion(DiffusionConfig())
    assert d.timesteps.tolist() == [999, 799, 599, 400, 200]
    calls = []

    def clean(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls.append(int(t))
        return torch.full_like(x, 0.25)

    out = d.sample(clean, torch.randn(3, 4))
    assert calls == [999, 799, 599, 400, 200]
    # a model that always predicts the same clean sample must be solved to exactly that sample
    torch.testing.assert_close(out, torch.full((3, 4), 0.25))


def test_add_noise_matches_ddpm() -> None:
    cfg = DiffusionConfig()
    ours = Diffusion(cfg)
    ref = DDPMScheduler(num_train_timesteps=cfg.train_timesteps, beta_schedule=cfg.beta_schedule)
    x0, noise = torch.randn(4, 6, 8, 3), torch.randn(4, 6, 8, 3)
    t = torch.tensor([0, 10, 500, 999])
    torch.testing.assert_close(ours.add_noise(x0, noise, t), ref.add_noise(x0, noise, t))
    g = torch.Generator().manual_seed(0)
    ts = ours.sample_timesteps(4000, torch.device("cpu"), g)
    assert ts.min() >= 0 and ts.max() < cfg.train_timesteps and ts.float().std() > 250


def test_normalizer_round_trip_and_fit() -> None:
    norm = TrajectoryNormalizer(4, [1.0, 0.0, 0.0], [2.0, 1.0, 0.5])
    traj = torch.randn(5, 4, 3)
    torch.testing.assert_close(norm.denormalize(norm.normalize(traj)), traj)
    data = torch.randn(500, 4, 3) * torch.tensor([3.0, 1.0, 0.1]) + torch.tensor([8.0, 0.5, 0.0])
    data[0, 2] = float("nan")  # missing poses are ignored
    norm.fit(data)
    assert torch.allclose(norm.mean[:, 0], torch.full((4,), 8.0), atol=0.4)
    assert torch.allclose(norm.std[:, 0], torch.full((4,), 3.0), atol=0.3)
    n = norm.normalize(data[1:])
    assert abs(n.mean()) < 0.1 and abs(n.std() - 1) < 0.1


def test_kinematics() -> None:
    traj = torch.tensor([[1.0, 0.0, 0.0], [2.0, 1.0, 0.0], [2.0, 1.0, 0.0]])
    v = velocities(traj, dt=0.5)
    torch.testing.assert_close(v, torch.tensor([[2.0, 0.0], [2.0, 2.0], [0.0, 0.0]]))
    wrapped = wrap_angle(torch.tensor([6.2, -6.2, 0.5, 3 * torch.pi]))
    torch.testing.assert_close(
        wrapped, torch.tensor([6.2 - 2 * torch.pi, 2 * torch.pi - 6.2, 0.5, -torch.pi])
    )
