"""The DAWN interaction loop, its inference-time switches, the trained variants' loops and saved weights."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from dawn_data.errors import DawnDataError
from dawn_model.dawn import DAWN
from dawn_model.serialization import load_model, load_weights, read_config, save_model
from tests.fixtures.model_support import inputs, one_torch_thread, tiny_model


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _count_calls(model: DAWN) -> Counter:
    calls: Counter = Counter()
    for name in ("encoder", "resampler", "denoiser", "predictor"):
        module = getattr(model, name)
        module.register_forward_hook(lambda *_, n=name: calls.update([n]))
    for name, obj in (("rollout", model.predictor), ("solve", model), ("encode", model.resampler)):
        original = getattr(obj, name)

        def wrapped(*args, _original=original, _name=name, **kwargs):
            calls.update([_name])
            return _original(*args, **kwargs)

        setattr(obj, name, wrapped)
    return calls


def _plan(model: DAWN, x: dict, seed: int = 7, **options) -> object:
    gen = torch.Generator().manual_seed(seed)
    return model.plan(x["video"], x["ego_status"], x["command"], generator=gen, **options)


def test_plan_shapes() -> None:
    model = tiny_model()
    x = inputs(model, batch=2)
    out = _plan(model, x)
    m, h = model.cfg.denoiser.modes, model.cfg.trajectory.poses
    assert out.trajectory.shape == (2, h, 3) and out.modes.shape == (2, m, h, 3)
    torch.testing.assert_close(out.scores.sum(-1), torch.ones(2))
    best = out.scores.argmax(-1)
    torch.testing.assert_close(out.trajectory, out.modes[torch.arange(2), best])
    assert len(out.hypotheses) == model.cfg.interaction.rounds + 1
    torch.testing.assert_close(out.hypotheses[-1], out.modes)  # tau = H(a_K)
    steps, nz, d = model.cfg.rollout_steps, model.cfg.resampler.num_latents, model.cfg.resampler.latent_dim
    assert [w.shape for w in out.worlds] == [(2, m, steps, nz, d)] * model.cfg.interaction.rounds


@pytest.mark.parametrize("rounds", [0, 1, 3, 5])
def test_loop_runs_k_rounds_and_encodes_once(rounds: int) -> None:
    model = tiny_model()
    calls = _count_calls(model)
    x = inputs(model)
    _plan(model, x, rounds=rounds)
    steps = model.cfg.diffusion.sample_steps
    assert calls["encoder"] == 1 and calls["encode"] == 1  # once per sample, not once per round
    assert calls["rollout"] == rounds
    assert calls["predictor"] == 0  # inference never uses the teacher-forced pass
    assert calls["solve"] == rounds + 1
    assert calls["denoiser"] == steps * (rounds + 1)


def test_zero_horizon_means_the_proposal_only() -> None:
    model = tiny_model()
    calls = _count_calls(model)
    out = _plan(model, inputs(model), horizon_s=0.0)
    assert calls["rollout"] == 0 and out.worlds == [] and calls["solve"] == 1
    torch.testing.assert_close(out.modes, _plan(model, inputs(model), rounds=0).modes)


def test_switches_cannot_switch_on_untrained_parts() -> None:
    model = tiny_model()  # trained (configured) with a 1.5 s rollout and both coupling directions
    x = inputs(model)
    with pytest.raises(ValueError, match="exceeds the 1.5 s"):
        _plan(model, x, horizon_s=2.0)
    cut = tiny_model(interaction={"world_to_action": False})
    with pytest.raises(ValueError, match="trained without world -> action"):
        _plan(cut, x, world_to_action=True)
    proposal = tiny_model(interaction={"rounds": 0, "train_rounds": 0})
    assert proposal.predictor is None and not proposal.denoiser.refinement
    with pytest.raises(ValueError, match="proposal only"):
        _plan(proposal, x, rounds=2)
    assert _plan(proposal, x).worlds == []


def test_rounds_beyond_the_trained_ones_repeat_the_last_trained_query() -> None:
    model = tiny_model()  # R = 2 trained rounds, K = 3 at inference
    assert model.denoiser.q_ref.shape[0] == model.cfg.interaction.train_rounds == 2
    x = inputs(model)
    z, c = model.encode(x["video"]), model.conditioning(x["ego_status"], x["command"])
    d = model.denoiser
    kv = d.project_memory(d.memory(c, context=z))
    noisy, hyp = torch.randn(2, d.modes, d.poses, 3), torch.randn(2, d.modes, d.poses, 3)
    t = torch.tensor([3, 3])
    with torch.no_grad():
        last, beyond, first = (d(noisy, t, c, kv, role, hyp) for role in (1, 2, 0))
    torch.testing.assert_close(beyond, last, atol=0, rtol=0)
    assert not torch.allclose(first, last)


def test_one_rollout_then_one_plan() -> None:
    model = tiny_model(interaction={"interactive": False, "rounds": 1, "train_rounds": 1})
    assert not model.denoiser.refinement  # no refinement role, no a_0 fed anywhere
    calls = _count_calls(model)
    actions = []
    rollout = model.predictor.rollout
    model.predictor.rollout = lambda z, c, a, s: (actions.append(a), rollout(z, c, a, s))[1]
    x = inputs(model)
    out = _plan(model, x)
    assert calls["rollout"] == 1 and calls["solve"] == 1 and actions == [None]
    assert len(out.hypotheses) == 1 and len(out.worlds) == 1
    assert out.worlds[0].shape[1] == model.cfg.rollout_steps
    for bad in ({"rounds": 2}, {"rounds": 0}, {"horizon_s": 0.0}):
        with pytest.raises(ValueError, match="exactly one round"):
            _plan(model, x, **bad)


def test_backbone_only_plans_from_the_dense_encoder_tokens() -> None:
    model = tiny_model(resampler={"enabled": False}, interaction={"rounds": 0, "train_rounds": 0})
    assert model.resampler is None and model.predictor is None
    x = inputs(model)
    z = model.encode(x["video"])
    assert z.shape == (2, model.cfg.encoder.num_tokens, model.cfg.encoder.dim)
    out = _plan(model, x)
    assert out.trajectory.shape == (2, model.cfg.trajectory.poses, 3) and out.worlds == []


def test_rounds_change_the_plan() -> None:
    model = tiny_model()
    x = inputs(model)
    one, three = _plan(model, x, rounds=1), _plan(model, x, rounds=3)
    torch.testing.assert_close(one.hypotheses[0], three.hypotheses[0])  # same seed, same proposal
    assert not torch.allclose(one.modes, three.modes, atol=1e-4)


def test_no_action_to_world_gives_the_same_world_every_round() -> None:
    model = tiny_model()
    calls = _count_calls(model)
    x = inputs(model)
    cut = _plan(model, x, action_to_world=False)
    assert calls["rollout"] == 1  # the action-free world is rolled out once and serves every round
    for world in cut.worlds[1:]:
        torch.testing.assert_close(world, cut.worlds[0])
    full = _plan(model, x)
    assert not torch.allclose(full.worlds[0], full.worlds[1], atol=1e-4)
    # per mode the world also depends on that mode's action only when actions are fed
    assert not torch.allclose(full.worlds[0][:, 0], full.worlds[0][:, 1], atol=1e-4)


def test_no_world_to_action_ignores_the_rolled_out_world() -> None:
    model = tiny_model()
    x = inputs(model)
    rollout = model.predictor.rollout

    def plan_with_world_offset(offset: float, **options) -> torch.Tensor:
        model.predictor.rollout = lambda *a, **k: rollout(*a, **k) + offset
        try:
            return _plan(model, x, **options).modes
        finally:
            model.predictor.rollout = rollout

    calls = _count_calls(model)
    cut_a = plan_with_world_offset(0.0, world_to_action=False)
    cut_b = plan_with_world_offset(3.0, world_to_action=False)
    torch.testing.assert_close(cut_a, cut_b, atol=0, rtol=0)
    assert calls["rollout"] == 0  # nothing would read a rollout
    full_a, full_b = plan_with_world_offset(0.0), plan_with_world_offset(3.0)
    assert not torch.allclose(full_a, full_b, atol=1e-4)


def test_best_mode_rollout_shares_one_world() -> None:
    model = tiny_model()
    out = _plan(model, inputs(model), rollout_modes="best")
    steps, nz, d = model.cfg.rollout_steps, model.cfg.resampler.num_latents, model.cfg.resampler.latent_dim
    assert out.worlds[0].shape == (2, steps, nz, d)


def test_trajectory_prompt_replaces_the_proposal() -> None:
    model = tiny_model()
    calls = _count_calls(model)
    x = inputs(model)
    prompt = x["trajectory"]
    out = _plan(model, x, prompt=prompt, rounds=2)
    assert calls["solve"] == 2 and calls["rollout"] == 2
    for mode in range(model.cfg.denoiser.modes):
        torch.testing.assert_close(out.hypotheses[0][:, mode], prompt)
    other = _plan(model, x, prompt=prompt + 1.0, rounds=2)
    assert not torch.allclose(out.modes, other.modes, atol=1e-4)
    with pytest.raises(ValueError, match="at least one round"):
        _plan(model, x, prompt=prompt, rounds=0)


def test_resampler_token_count_is_a_switch() -> None:
    model = tiny_model(resampler={"num_latents": 8})
    out = _plan(model, inputs(model))
    assert out.worlds[0].shape[3] == 8


def test_cached_latents_give_the_same_plan_as_video() -> None:
    model = tiny_model()
    x = inputs(model)
    z = model.encode(x["video"])
    gen = torch.Generator().manual_seed(7)
    cached = model.plan_from_latents(z, x["ego_status"], x["command"], generator=gen)
    torch.testing.assert_close(cached.modes, _plan(model, x).modes)


def test_saved_and_reloaded_model_gives_identical_outputs(tmp_path: Path) -> None:
    model = tiny_model(seed=3)
    with torch.no_grad():
        model.normalizer.std.mul_(1.5)  # buffers travel with the weights
    path = tmp_path / "dawn.safetensors"
    save_model(model, path)
    x = inputs(model)
    reloaded = load_model(path).eval()
    assert read_config(path) == model.cfg
    torch.testing.assert_close(reloaded.normalizer.std, model.normalizer.std)
    torch.testing.assert_close(_plan(reloaded, x).modes, _plan(model, x).modes, atol=0, rtol=0)
    fresh = tiny_model(seed=4)
    assert not torch.allclose(_plan(fresh, x).modes, _plan(model, x).modes)
    load_weights(fresh, path)
    torch.testing.assert_close(_plan(fresh, x).modes, _plan(model, x).modes, atol=0, rtol=0)


def test_weights_of_another_configuration_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "dawn.safetensors"
    save_model(tiny_model(), path)
    with pytest.raises(DawnDataError, match="do not match the model"):
        load_weights(tiny_model(denoiser={"dim": 48, "heads": 2}), path)
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(DawnDataError, match="not a readable safetensors"):
        load_weights(tiny_model(), tmp_path / "junk.safetensors")
