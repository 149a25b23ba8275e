"""Fewer solver steps for refinements from the hypothesis, and what the solves of one sample reuse."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator

import pytest
import torch
from torch import Tensor

from dawn_model.config import DiffusionConfig
from dawn_model.dawn import DAWN, ActionState, PlanOutput
from dawn_model.diffusion import Diffusion
from dawn_model.modules.denoiser import PROPOSAL
from tests.fixtures.model_support import inputs, one_torch_thread, tiny_config, tiny_model


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _model(refine_steps: int = 0, **sections: dict) -> DAWN:
    """A tiny anchored, truncated model whose refinements start from the hypothesis."""
    return tiny_model(
        denoiser={"anchors": True, "refine_start": "hypothesis"},
        diffusion={"truncation": 0.1, "sample_steps": 5, "refine_steps": refine_steps},
        **sections,
    )


def _plan(model: DAWN, seed: int = 3, **options: object) -> PlanOutput:
    x = inputs(model, batch=2)
    gen = torch.Generator().manual_seed(seed)
    return model.plan(x["video"], x["ego_status"], x["command"], generator=gen, **options)


def _timesteps_seen(model: DAWN) -> list[list[int]]:
    """Per denoiser solve, the timesteps of its denoiser calls (recorded by a forward hook)."""
    solves: list[list[int]] = []
    original = model.solve

    def solve(*args: object, **kwargs: object) -> ActionState:
        solves.append([])
        return original(*args, **kwargs)

    model.solve = solve  # type: ignore[method-assign]
    model.denoiser.register_forward_hook(lambda _m, args, _out: solves[-1].append(int(args[1][0])))
    return solves


def test_refinements_from_the_hypothesis_take_refine_steps() -> None:
    model = _model(refine_steps=2, interaction={"rounds": 3})
    solves = _timesteps_seen(model)
    _plan(model)
    # the proposal: 5 steps over the truncated 100 timesteps; each of the 3 rounds: 2 steps from t = 99
    assert solves == [[99, 79, 59, 40, 20]] + [[99, 50]] * 3


def test_refine_steps_equal_to_sample_steps_is_the_default_exactly() -> None:
    default, same = _model(refine_steps=0), _model(refine_steps=5)
    assert same.cfg.diffusion.refinement_steps == default.cfg.diffusion.refinement_steps == 5
    a, b = _plan(default), _plan(same)
    for x, y in zip(
        (a.modes, a.scores, *a.hypotheses, *a.worlds),
        (b.modes, b.scores, *b.hypotheses, *b.worlds),
        strict=True,
    ):
        assert torch.equal(x, y)


def test_fewer_refine_steps_change_only_the_refinements() -> None:
    full, short = _plan(_model(refine_steps=0)), _plan(_model(refine_steps=2))
    assert torch.equal(full.hypotheses[0], short.hypotheses[0])  # the proposal keeps its 5 steps
    assert not torch.allclose(full.hypotheses[1], short.hypotheses[1])


def _reference_solve(model: DAWN, c: Tensor, memory: Tensor, role: int, hypothesis: Tensor | None, gen):
    """A solve that recomputes everything at every step: the denoiser's plain forward."""
    den = model.denoiser
    b = c.shape[0]
    kv = [
        block.cross.project_context(memory.flatten(0, 1) if memory.ndim == 4 else memory)
        for block in den.blocks
    ]
    prior = model.mode_prior(b, hypothesis)
    diffusion = model.refine_diffusion if hypothesis is not None else model.diffusion
    last = {}

    def fn(x: Tensor, t: Tensor) -> Tensor:
        poses, last["logits"] = model.action_head(den(x, t.expand(b), c, kv, role, hypothesis))
        return poses

    noise = torch.randn((b, den.modes, den.poses, 3), generator=gen)
    return ActionState(diffusion.sample(fn, diffusion.initial(noise, prior)), last["logits"].float())


@pytest.mark.parametrize("rollout_modes", ["all", "best"])
def test_reused_conditions_and_role_tokens_give_the_plain_loop(rollout_modes: str) -> None:
    model = _model(refine_steps=2, interaction={"rounds": 3, "rollout_modes": rollout_modes})
    x = inputs(model, batch=2)
    with torch.no_grad():
        z, c = model.encode(x["video"]), model.conditioning(x["ego_status"], x["command"])
        out = model.interact(z, c, generator=torch.Generator().manual_seed(5))
        gen = torch.Generator().manual_seed(5)
        state = _reference_solve(model, c, model.denoiser.memory(c, context=z), PROPOSAL, None, gen)
        hypotheses = [state.trajectory]
        for k in range(3):
            z_fut = model.rollout(z, c, state, model.cfg.rollout_steps, rollout_modes)
            memory = model.denoiser.memory(c, future=z_fut)
            state = _reference_solve(model, c, memory, k, state.trajectory, gen)
            hypotheses.append(state.trajectory)
    for ours, plain in zip(out.hypotheses, hypotheses, strict=True):
        torch.testing.assert_close(ours, model.normalizer.denormalize(plain), rtol=0, atol=1e-6)
    torch.testing.assert_close(out.scores, state.logits.softmax(-1), rtol=0, atol=1e-6)


def test_one_time_embedding_per_timestep_and_interaction() -> None:
    model = _model(refine_steps=2, interaction={"rounds": 3})
    seen: Counter = Counter()
    model.denoiser.t_embed.register_forward_hook(lambda _m, args, _out: seen.update([int(args[0][0])]))
    calls = Counter()
    model.denoiser.register_forward_hook(lambda *_: calls.update(["denoiser"]))
    _plan(model)
    assert calls["denoiser"] == 5 + 3 * 2
    # 99 opens every solve, 50 every refinement: each timestep is embedded (and modulated) once
    assert seen == Counter({99: 1, 79: 1, 59: 1, 40: 1, 20: 1, 50: 1})


def test_diffusion_with_fewer_steps_keeps_the_schedule() -> None:
    cfg = DiffusionConfig(truncation=0.1, sample_steps=5)
    two = Diffusion(cfg, steps=2)
    assert two.timesteps.tolist() == [99, 50] and Diffusion(cfg).timesteps.tolist() == [99, 79, 59, 40, 20]
    torch.testing.assert_close(two.alphas_cumprod, Diffusion(cfg).alphas_cumprod)
    with pytest.raises(ValueError, match="solver steps"):
        Diffusion(cfg, steps=101)


@pytest.mark.parametrize(
    ("sections", "message"),
    [
        ({"diffusion": {"truncation": 0.1, "refine_steps": 101}}, "refine_steps = 101 exceeds"),
        ({"diffusion": {"refine_steps": -1}}, "refine_steps = -1"),
        ({"diffusion": {"sample_steps": 5, "refine_steps": 2}}, "refine_start"),  # anchors: refused
    ],
)
def test_refine_steps_is_checked(sections: dict, message: str) -> None:
    with pytest.raises(Exception, match=message):
        tiny_config(**sections)
