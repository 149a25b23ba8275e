"""The training objectives of stages 2-4 on the tiny model: what each trains, per trained variant."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from dawn_model.losses import reconstruction_loss
from dawn_model.modules.denoiser import PROPOSAL
from dawn_model.train.stage2 import ResamplerObjective, mean_window_control
from dawn_model.train.stage3 import WorldObjective
from dawn_model.train.stage4 import JointObjective
from tests.fixtures.model_support import inputs, one_torch_thread, tiny_model


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _stage4(model, x, **kwargs):
    z = model.encode(x["video"]).detach()
    return JointObjective(model)(
        z=z,
        ego_status=x["ego_status"],
        command=x["command"],
        trajectory=x["trajectory"],
        z_target=x["z_target"],
        generator=torch.Generator().manual_seed(0),
        **kwargs,
    )


def _spy(model) -> dict[str, list]:
    """Record the actions the predictor rolls out under, the denoiser's roles and the no-grad solves."""
    seen: dict[str, list] = {"rollout_actions": [], "roles": [], "solves": []}
    if model.predictor is not None:
        rollout = model.predictor.rollout
        model.predictor.rollout = lambda z, c, a, s: (seen["rollout_actions"].append(a), rollout(z, c, a, s))[
            1
        ]

    def role(module, args, kwargs):
        seen["roles"].append(args[4] if len(args) > 4 else kwargs.get("role", PROPOSAL))

    model.denoiser.register_forward_pre_hook(role, with_kwargs=True)
    solve = model.solve
    model.solve = lambda *a, **k: (seen["solves"].append(1), solve(*a, **k))[1]
    return seen


def test_stage4_trains_proposal_rounds_and_predictor() -> None:
    model = tiny_model().train()
    x = inputs(model)
    seen = _spy(model)
    out = _stage4(model, x)
    for key in ("total", "planning", "world", "classification", "regression", "velocity", "yaw"):
        assert torch.isfinite(out[key]) and out[key].ndim == 0, key
    assert float(out["world"].detach()) > 0
    r = model.cfg.interaction.train_rounds
    # "solver" hypotheses (the seed's a_r = G(...)): each role has one training step, and every role but
    # the last one no-grad solve of sample_steps denoiser calls that hands a_r on to the next round;
    # every trained round has its own query
    steps = model.cfg.diffusion.sample_steps
    counts = [seen["roles"].count(role) for role in (PROPOSAL, *range(r))]
    assert counts == [1 + steps] * r + [1] and len(seen["solves"]) == r
    assert len(seen["rollout_actions"]) == r and all(a is not None for a in seen["rollout_actions"])
    out["total"].backward()
    for name in ("predictor", "denoiser", "action_head", "conditioning"):
        grads = [p.grad for p in getattr(model, name).parameters() if p.requires_grad]
        assert all(g is not None for g in grads), f"{name} has parameters without gradient"
        assert sum(float(g.abs().sum()) for g in grads) > 0, name
    assert all(p.grad is None for p in model.encoder.parameters())


def test_stage4_without_action_to_world_rolls_one_passive_world() -> None:
    model = tiny_model(interaction={"action_to_world": False, "train_hypotheses": "one_step"}).train()
    seen = _spy(model)
    out = _stage4(model, inputs(model))
    out["total"].backward()
    assert seen["rollout_actions"] == [None] and not seen["solves"]
    assert model.predictor.action_in.weight.grad is None  # actions never reach P


def test_stage4_without_world_to_action_refines_on_the_context() -> None:
    model = tiny_model(interaction={"world_to_action": False, "train_hypotheses": "one_step"}).train()
    assert model.denoiser.future_time is None  # nothing reads a rolled-out world
    out = _stage4(model, inputs(model))
    out["total"].backward()
    assert float(out["world"].detach()) > 0  # the predictor is still trained jointly by the world loss
    assert model.predictor.latent_out.weight.grad is not None
    assert model.denoiser.source.grad[model.denoiser.SOURCE_FUTURE].abs().sum() == 0


def test_stage4_one_rollout_then_one_plan() -> None:
    model = tiny_model(interaction={"interactive": False, "rounds": 1, "train_rounds": 1}).train()
    seen = _spy(model)
    out = _stage4(model, inputs(model))
    assert seen["rollout_actions"] == [None]  # the world is rolled out from the context alone
    assert seen["roles"] == [PROPOSAL] and not seen["solves"]  # one plan, no a_0 anywhere
    out["total"].backward()
    assert float(out["world"].detach()) > 0 and model.predictor.action_in.weight.grad is None
    assert model.denoiser.source.grad[model.denoiser.SOURCE_CONTEXT].abs().sum() == 0


@pytest.mark.parametrize("backbone", [False, True])
def test_stage4_proposal_only(backbone: bool) -> None:
    sections = {"interaction": {"rounds": 0, "train_rounds": 0}}
    if backbone:
        sections["resampler"] = {"enabled": False}
    model = tiny_model(**sections).train()
    x = inputs(model)
    seen = _spy(model)
    out = _stage4(model, {**x, "z_target": None})
    assert seen["roles"] == [PROPOSAL] and float(out["world"]) == 0
    out["total"].backward()
    assert model.denoiser.q_prop.grad.abs().sum() > 0


def test_stage3_world_objective_is_action_free() -> None:
    model = tiny_model().train()
    x = inputs(model)
    z = model.encode(x["video"]).detach()
    actions = []
    forward = model.predictor.forward
    model.predictor.forward = lambda z, c, a, f: (actions.append(a), forward(z, c, a, f))[1]
    out = WorldObjective(model)(z=z, ego_status=x["ego_status"], command=x["command"], z_target=x["z_target"])
    out["total"].backward()
    assert actions == [None] and float(out["world"].detach()) > 0
    assert model.predictor.latent_in.weight.grad is not None and model.denoiser.q_prop.grad is None
    with pytest.raises(ValueError, match="no world predictor"):
        WorldObjective(tiny_model(interaction={"rounds": 0, "train_rounds": 0}))


def test_stage2_objective_trains_resampler_decoder_and_aux_planner() -> None:
    model = tiny_model().train()
    x = inputs(model)
    objective = ResamplerObjective(model)
    assert set(objective.stage_modules()) == {"decoder", "aux_denoiser", "aux_head"}
    assert not any(k.startswith(("aux_", "decoder")) for k in model.state_dict())  # not in DAWN
    dense = model.encoder(x["video"]).detach()
    s2 = objective(dense=dense, ego_status=x["ego_status"], command=x["command"], trajectory=x["trajectory"])
    s2["total"].backward()
    assert float(s2["reconstruction"].detach()) > 0 and torch.isfinite(s2["aux_planning"])
    assert objective.aux_denoiser.q_prop.grad is not None and model.resampler.latents.grad is not None
    assert objective.decoder.dense_queries.grad is not None
    assert model.denoiser.q_prop.grad is None  # the main planner is not part of stage 2


def test_stage2_reports_the_mean_window_control() -> None:
    """Beside the reconstruction, stage 2 logs the loss of a decoder that ignores z and writes the mean
    window: the level at which z carries nothing of the image."""
    model = tiny_model().train()
    x = inputs(model, batch=3)
    dense = model.encoder(x["video"]).detach()
    out = ResamplerObjective(model)(dense=dense)
    expected = ((dense - dense.mean(dim=0, keepdim=True)) ** 2).mean() * 3 / 2
    torch.testing.assert_close(out["reconstruction_mean_baseline"], expected)
    assert not out["reconstruction_mean_baseline"].requires_grad
    assert torch.isnan(mean_window_control(dense[:1], "mse"))  # one window has no mean to be told from


@pytest.mark.parametrize("kind", ["mse", "l1"])
def test_mean_window_control_is_what_writing_the_true_mean_scores(kind: str) -> None:
    """Averaged over batches of 8 windows, the control equals the loss of the decoder that writes the
    distribution's true mean window (the batch's own mean, which holds the window, scores less)."""
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(1, 5, 4, generator=g)
    batches = mean + 0.7 * torch.randn(400, 8, 5, 4, generator=g)
    control = torch.stack([mean_window_control(b, kind) for b in batches]).mean()
    true_mean = torch.stack([reconstruction_loss(mean.expand_as(b), b, kind) for b in batches]).mean()
    own = torch.stack([reconstruction_loss(b.mean(0, keepdim=True).expand_as(b), b, kind) for b in batches])
    assert float(control) == pytest.approx(float(true_mean), rel=0.02)
    assert float(own.mean()) < 0.95 * float(true_mean)


@pytest.mark.parametrize("reads_status", [True, False])
def test_stage2_aux_planner_reads_the_ego_status_only_when_asked(reads_status: bool) -> None:
    """aux_ego_status = false hands the auxiliary planner the status as unknown, so its loss cannot depend
    on the status and the plan it is trained towards must come through z."""
    model = tiny_model(resampler={"aux_ego_status": reads_status}).train()
    x = inputs(model)
    dense = model.encoder(x["video"]).detach()
    objective = ResamplerObjective(model)
    with torch.no_grad():  # open the fresh auxiliary planner's zero-initialised gates and head
        for p in (*objective.aux_denoiser.parameters(), *objective.aux_head.parameters()):
            p.add_(torch.randn_like(p) * 0.1)
    losses = []
    for status in (x["ego_status"], x["ego_status"] + 5.0):
        torch.manual_seed(0)  # the same noise and timesteps for both statuses
        out = objective(dense=dense, ego_status=status, command=x["command"], trajectory=x["trajectory"])
        losses.append(float(out["aux_planning"].detach()))
    assert all(map(torch.isfinite, map(torch.tensor, losses)))
    assert (losses[0] != losses[1]) == reads_status


def test_tiny_model_overfits_one_batch() -> None:
    """From random clips to their random trajectories, end to end through the encoder, in seconds."""
    model = tiny_model(perturb=False, interaction={"train_rounds": 1, "horizon_s": 1.0, "rounds": 1})
    x = inputs(model, batch=4, seed=5)
    model.normalizer.fit(torch.cat([x["trajectory"]] * 2))
    steps = 300
    opt = torch.optim.AdamW(model.parameters(), lr=5e-3, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=5e-3, total_steps=steps, pct_start=0.1)
    gen = torch.Generator().manual_seed(0)
    objective = JointObjective(model)
    model.train()
    regression = []
    for _ in range(steps):
        out = objective(
            z=model.encode(x["video"]),
            ego_status=x["ego_status"],
            command=x["command"],
            trajectory=x["trajectory"],
            z_target=x["z_target"],
            generator=gen,
        )
        opt.zero_grad()
        out["total"].backward()
        opt.step()
        schedule.step()
        regression.append(float(out["regression"].detach()))
    start, end = sum(regression[:20]) / 20, sum(regression[-20:]) / 20  # metres, winner mode
    assert end < 0.08 * start and end < 0.15, f"regression went from {start:.3f} m to {end:.3f} m"
    model.eval()
    gen = torch.Generator().manual_seed(7)
    plan = model.plan(x["video"], x["ego_status"], x["command"], generator=gen)
    l2 = (plan.trajectory[..., :2] - x["trajectory"][..., :2]).norm(dim=-1).mean()
    assert float(l2) < 0.25, f"sampled plans miss the memorised trajectories by {float(l2):.3f} m"
