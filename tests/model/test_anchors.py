"""Mode anchors and truncated diffusion: k-means anchors, the truncated schedule, anchor-assigned losses."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch

from dawn_model.config import DiffusionConfig, LossConfig
from dawn_model.diffusion import Diffusion
from dawn_model.losses import planning_loss
from dawn_model.train.planning import PlanningTargets
from dawn_model.train.stage4 import JointObjective
from dawn_model.trajectory import kmeans_anchors
from tests.fixtures.model_support import inputs, one_torch_thread, tiny_model


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _arc(speed: float, yaw_rate: float, poses: int = 4, dt: float = 0.5) -> torch.Tensor:
    t = torch.arange(1, poses + 1, dtype=torch.float64) * dt
    if yaw_rate == 0:
        x, y = speed * t, torch.zeros_like(t)
    else:
        x, y = speed / yaw_rate * torch.sin(yaw_rate * t), speed / yaw_rate * (1 - torch.cos(yaw_rate * t))
    return torch.stack((x, y, yaw_rate * t), dim=-1)


def _corpus(jitter: float = 0.05, per_cluster: int = 20) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Three maneuvers (slow straight, fast left turn, fast straight), each with small pose jitter."""
    g = torch.Generator().manual_seed(0)
    centres = [_arc(2.0, 0.0), _arc(8.0, 0.4), _arc(8.0, 0.0)]
    trajs = [
        c + jitter * torch.randn(per_cluster, *c.shape, generator=g, dtype=torch.float64) for c in centres
    ]
    return torch.cat(trajs).float(), centres


def test_kmeans_anchors_find_the_maneuvers_in_a_fixed_order() -> None:
    trajs, centres = _corpus()
    anchors = kmeans_anchors(trajs, 3)
    assert anchors.shape == (3, 4, 3) and anchors.dtype == torch.float32
    # ordered by the final pose's forward distance: slow (4 m), the turn (14.3 m), straight (16 m)
    for anchor, centre in zip(anchors, centres, strict=True):
        torch.testing.assert_close(anchor.double(), centre, atol=0.05, rtol=0)
    shuffled = trajs[torch.randperm(len(trajs), generator=torch.Generator().manual_seed(3))]
    torch.testing.assert_close(kmeans_anchors(shuffled, 3), anchors, atol=1e-5, rtol=0)


def test_kmeans_anchors_skip_incomplete_futures_and_repeat_when_short() -> None:
    trajs, centres = _corpus(per_cluster=1)
    broken = trajs.clone()
    broken[0, 2] = float("nan")  # the slow one loses a pose
    anchors = kmeans_anchors(broken, 4)
    assert torch.isfinite(anchors).all()
    # two complete futures for four anchors: each appears, nothing is invented between them
    for a in anchors:
        assert min(float((a - t).abs().max()) for t in broken[1:]) < 1e-5
    with pytest.raises(ValueError, match="no complete trajectory"):
        kmeans_anchors(torch.full((2, 4, 3), float("nan")), 2)


def test_truncated_schedule_stays_in_the_low_noise_range() -> None:
    full = Diffusion(DiffusionConfig())
    cut = Diffusion(DiffusionConfig(truncation=0.1, sample_steps=5))
    assert cut.cfg.active_timesteps == 100
    assert cut.timesteps.tolist() == [99, 79, 59, 40, 20]
    assert int(cut.sample_timesteps(500, torch.device("cpu"), torch.Generator().manual_seed(0)).max()) < 100
    assert int(full.sample_timesteps(500, torch.device("cpu"), torch.Generator().manual_seed(0)).max()) > 900
    prior = torch.full((2, 3, 4, 3), 2.0)
    noise = torch.randn(prior.shape, generator=torch.Generator().manual_seed(1))
    start = cut.initial(noise, prior)
    abar = float(cut.alphas_cumprod[99])
    torch.testing.assert_close(start, math.sqrt(abar) * prior + math.sqrt(1 - abar) * noise)
    assert torch.equal(full.initial(noise), noise)  # untruncated, no prior: pure noise as before
    # a solve whose model always predicts the prior ends exactly on it
    out = cut.sample(lambda x, t: prior, start)
    torch.testing.assert_close(out, prior)


def test_given_assignment_overrides_winner_take_all() -> None:
    gt = _arc(5.0, 0.0).float().unsqueeze(0)
    pred = torch.stack((gt[0], gt[0] + 1.0, gt[0] + 3.0)).unsqueeze(0)  # mode 0 is exact
    logits = torch.tensor([[0.0, 5.0, 2.0]])
    wta = planning_loss(pred, logits, gt, LossConfig(), 0.5)
    given = planning_loss(pred, logits, gt, LossConfig(), 0.5, winner=torch.tensor([2]))
    assert int(wta["winner"]) == 0 and float(wta["regression"]) == pytest.approx(0.0, abs=1e-6)
    assert int(given["winner"]) == 2
    assert float(given["regression"]) == pytest.approx(6.0, abs=1e-5)  # |3| in x plus |3| in y
    log_p = logits.log_softmax(-1)[0]
    assert float(wta["classification"]) == pytest.approx(-float(log_p[0]), abs=1e-5)
    assert float(given["classification"]) == pytest.approx(-float(log_p[2]), abs=1e-5)


def test_anchored_model_assigns_modes_by_anchor_and_starts_there() -> None:
    model = tiny_model(denoiser={"anchors": True}, diffusion={"truncation": 0.05})
    trajs, centres = _corpus()
    model.fit_trajectories(trajs)
    torch.testing.assert_close(model.anchors.double(), torch.stack(centres), atol=0.05, rtol=0)
    x = inputs(model, batch=3)
    gt = torch.stack(centres).float() + 0.3
    assert PlanningTargets(model, gt, None).assigned.tolist() == [0, 1, 2]
    prior = model.mode_prior(3)
    torch.testing.assert_close(model.normalizer.denormalize(prior[0]), model.anchors)
    # an untrained head predicts the normalisation mean; with a near-zero start the solver's first steps
    # still carry the anchors, so the modes of an untrained anchored planner differ from each other
    gen = torch.Generator().manual_seed(0)
    out = model.plan(x["video"], x["ego_status"], x["command"], generator=gen, rounds=0)
    spread = (out.modes[:, 0] - out.modes[:, 2]).abs().amax()
    assert torch.isfinite(out.modes).all() and float(spread) > 0.1


def test_anchored_stage4_classifier_learns_the_maneuver() -> None:
    """The mode score learns which maneuver the inputs announce: the failure of winner-take-all modes."""
    model = tiny_model(
        perturb=False,
        denoiser={"anchors": True},
        diffusion={"truncation": 0.1},
        interaction={"train_rounds": 1, "horizon_s": 0.5, "rounds": 1},
    )
    trajs, centres = _corpus(per_cluster=8)
    model.fit_trajectories(trajs)
    n = len(trajs)
    label = torch.arange(3).repeat_interleave(8)
    g = torch.Generator().manual_seed(4)
    ego = torch.randn(n, model.cfg.conditioning.num_inputs, generator=g)
    ego[:, 0] = label.float() * 2 - 2  # the maneuver is written in the first ego feature
    z = torch.randn(n, model.cfg.resampler.num_latents, model.cfg.resampler.latent_dim, generator=g)
    z_target = torch.randn(n, model.cfg.predictor.target_frames, *z.shape[1:], generator=g)
    command = torch.ones(n, dtype=torch.long)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(0)
    objective = JointObjective(model)
    model.train()
    for _ in range(150):
        out = objective(
            z=z, ego_status=ego, command=command, trajectory=trajs, z_target=z_target, generator=gen
        )
        opt.zero_grad()
        out["total"].backward()
        opt.step()
    assert float(out["classification"].detach()) < 0.2 * math.log(3)
    model.eval()
    plan = model.plan_from_latents(z, ego, command, generator=torch.Generator().manual_seed(1))
    assert (plan.scores.argmax(-1) == label).float().mean() == 1.0
    err = (plan.trajectory[..., :2] - trajs[..., :2]).norm(dim=-1).mean()
    assert float(err) < 0.3, f"planned maneuvers are {float(err):.2f} m off"


@pytest.mark.parametrize("refine_start", ["anchors", "hypothesis"])
def test_refinement_starts_from_the_anchors_or_the_previous_hypothesis(refine_start: str) -> None:
    model = tiny_model(
        denoiser={"anchors": True, "refine_start": refine_start},
        diffusion={"truncation": 0.1},
        interaction={"rounds": 2},
    )
    model.fit_trajectories(_corpus()[0])
    starts: list[torch.Tensor | None] = []
    initial = model.diffusion.initial

    def spy(noise: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        starts.append(None if prior is None else prior.clone())
        return initial(noise, prior)

    model.diffusion.initial = spy
    x = inputs(model, batch=2)
    out = model.plan(x["video"], x["ego_status"], x["command"], generator=torch.Generator().manual_seed(0))
    anchors = model.mode_prior(2)
    assert len(starts) == 3  # the proposal and two refinements
    torch.testing.assert_close(starts[0], anchors)
    for k in (1, 2):
        if refine_start == "anchors":
            torch.testing.assert_close(starts[k], anchors)
        else:  # round k starts from a_{k-1}, the normalised trajectories of the previous solve
            torch.testing.assert_close(model.normalizer.denormalize(starts[k]), out.hypotheses[k - 1])
