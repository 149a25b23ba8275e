"""Resampler, world predictor, action denoiser, action head and conditioning, one property at a time."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from dawn_model.config import ConditioningConfig, PredictorConfig, ResamplerConfig
from dawn_model.modules.conditioning import ConditionEncoder
from dawn_model.modules.denoiser import PROPOSAL, DiTBlock
from dawn_model.modules.predictor import WorldPredictor
from dawn_model.modules.resampler import AutoEncoderResampler, ResamplerDecoder
from tests.fixtures.model_support import one_torch_thread, tiny_model


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def test_resampler_shapes_and_token_count() -> None:
    cfg = ResamplerConfig(num_latents=5, dim=32, heads=4, encoder_layers=2, decoder_layers=1, latent_dim=12)
    res = AutoEncoderResampler(cfg, in_dim=20, num_tokens=30)
    decoder = ResamplerDecoder(cfg, in_dim=20, num_tokens=30)
    dense = torch.randn(3, 30, 20)
    z = res(dense)
    recon = decoder(z)
    assert z.shape == (3, 5, 12) and recon.shape == (3, 30, 20)
    assert len(res.encoder) == 2 and len(decoder.decoder) == 1
    assert not any(k.startswith(("decoder.", "dense_queries")) for k in res.state_dict())  # inference half
    try:
        res.encode(torch.randn(3, 31, 20))
    except ValueError as e:
        assert "30 tokens" in str(e)
    else:
        raise AssertionError("a wrong dense token count must be refused")


def _predictor(checkpointing: bool = False) -> WorldPredictor:
    torch.manual_seed(0)
    cfg = PredictorConfig(dim=32, depth=3, heads=4, checkpointing=checkpointing)
    return WorldPredictor(cfg, latent_dim=8, cond_dim=16, num_latents=3, poses=5).eval()


def _predictor_inputs(steps: int = 5) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(3)
    return (
        torch.randn(2, 3, 8, generator=g),  # z
        torch.randn(2, 2, 16, generator=g),  # c
        torch.randn(2, 5, 3, generator=g),  # action
        torch.randn(2, steps, 3, 8, generator=g),  # future latents
    )


def test_predictor_is_causal_in_its_latent_inputs() -> None:
    pred = _predictor()
    z, c, a, fut = _predictor_inputs()
    base = pred(z, c, a, fut)
    assert base.shape == fut.shape
    for k in range(fut.shape[1] - 1):  # future[:, k] is the input of step k+1
        changed = fut.clone()
        changed[:, k] += 5.0
        out = pred(z, c, a, changed)
        assert torch.allclose(out[:, : k + 1], base[:, : k + 1], atol=1e-6), f"input {k} leaked backwards"
        assert not torch.allclose(out[:, k + 1 :], base[:, k + 1 :], atol=1e-3), f"input {k} had no effect"
    # the target of the last step is never an input
    changed = fut.clone()
    changed[:, -1] += 5.0
    assert torch.equal(pred(z, c, a, changed), base)


def test_predictor_is_causal_in_the_action() -> None:
    pred = _predictor()
    z, c, a, fut = _predictor_inputs()
    base = pred(z, c, a, fut)
    for j in range(a.shape[1]):  # pose j+1 drives the transition into prediction j
        changed = a.clone()
        changed[:, j] += 3.0
        out = pred(z, c, changed, fut)
        assert torch.allclose(out[:, :j], base[:, :j], atol=1e-6), f"pose {j} leaked backwards"
        assert not torch.allclose(out[:, j], base[:, j], atol=1e-3), f"pose {j} had no effect"
    assert not torch.allclose(pred(z, c, None, fut), base, atol=1e-3)


def test_rollout_with_cache_equals_teacher_forcing_on_its_own_predictions() -> None:
    pred = _predictor()
    z, c, a, _ = _predictor_inputs()
    with torch.no_grad():
        rolled = pred.rollout(z, c, a, steps=5)
        forced = pred(z, c, a, rolled)
    assert rolled.shape == (2, 5, 3, 8)
    torch.testing.assert_close(rolled, forced, atol=1e-5, rtol=1e-5)
    assert pred.rollout(z, c, a, steps=0).shape == (2, 0, 3, 8)


def test_activation_checkpointing_changes_nothing_but_memory() -> None:
    plain, ckpt = _predictor(False).train(), _predictor(True).train()
    z, c, a, fut = _predictor_inputs()
    out_plain, out_ckpt = plain(z, c, a, fut), ckpt(z, c, a, fut)
    torch.testing.assert_close(out_plain, out_ckpt)
    out_plain.square().mean().backward()
    out_ckpt.square().mean().backward()
    for p1, p2 in zip(plain.parameters(), ckpt.parameters(), strict=True):
        torch.testing.assert_close(p1.grad, p2.grad)


def test_untrained_dit_block_is_the_identity() -> None:
    model = tiny_model(perturb=False)
    block = model.denoiser.blocks[0]
    assert isinstance(block, DiTBlock)
    assert block.adaLN_modulation[-1].out_features == 9 * model.cfg.denoiser.dim  # 9-way modulation
    x = torch.randn(2, 12, 32)
    cond = torch.randn(2, 32)
    kv = block.cross.project_context(torch.randn(2, 7, 32))
    assert torch.equal(block(x, block.modulation(cond), kv, modes=3), x)
    with torch.no_grad():  # the same block with open gates is not the identity: the check can fail
        block.adaLN_modulation[-1].bias.normal_()
    assert not torch.allclose(block(x, block.modulation(cond), kv, modes=3), x)


def test_untrained_planner_predicts_the_mean_trajectory() -> None:
    model = tiny_model(perturb=False)
    b, m, h = 2, model.cfg.denoiser.modes, model.cfg.trajectory.poses
    c = torch.randn(b, 2, 32)
    kv = model.denoiser.project_memory(model.denoiser.memory(c, context=torch.randn(b, 4, 24)))
    states = model.denoiser(torch.randn(b, m, h, 3), torch.tensor([10, 900]), c, kv, PROPOSAL)
    poses, logits = model.action_head(states)
    assert states.shape == (b, m, h, 32)
    assert torch.equal(poses, torch.zeros_like(poses)) and torch.equal(logits, torch.zeros_like(logits))


def test_per_mode_worlds_reach_only_their_own_mode() -> None:
    model = tiny_model(denoiser={"depth": 1})  # one block: no self-attention after the cross-attention
    den = model.denoiser
    b, m, h = 2, den.modes, den.poses
    g = torch.Generator().manual_seed(0)
    c = torch.randn(b, 2, 32, generator=g)
    fut = torch.randn(b, m, 3, 4, 24, generator=g)
    x_t, hyp = torch.randn(b, m, h, 3, generator=g), torch.randn(b, m, h, 3, generator=g)
    t = torch.tensor([100, 500])

    def run(future: torch.Tensor) -> torch.Tensor:
        return den(x_t, t, c, den.project_memory(den.memory(c, future=future)), 0, hyp)

    base = run(fut)
    changed = fut.clone()
    changed[1, 2] += 1.0  # the world of sample 1, mode 2
    out = run(changed)
    diff = (out - base).abs().amax(dim=(2, 3))  # (B, M)
    assert diff[1, 2] > 1e-3
    diff[1, 2] = 0
    assert diff.max() < 1e-6


def test_refinement_role_and_hypothesis_change_the_output() -> None:
    model = tiny_model()
    den = model.denoiser
    g = torch.Generator().manual_seed(0)
    c = torch.randn(1, 2, 32, generator=g)
    kv = den.project_memory(den.memory(c, context=torch.randn(1, 4, 24, generator=g)))
    x_t, hyp = torch.randn(1, den.modes, den.poses, 3, generator=g), torch.randn(1, den.modes, den.poses, 3)
    t = torch.tensor([300])
    prop = den(x_t, t, c, kv, PROPOSAL)
    r0, r1 = den(x_t, t, c, kv, 0, hyp), den(x_t, t, c, kv, 1, hyp)
    assert not torch.allclose(prop, r0, atol=1e-4) and not torch.allclose(r0, r1, atol=1e-4)
    assert not torch.allclose(r0, den(x_t, t, c, kv, 0, hyp + 1.0), atol=1e-4)
    # rounds beyond the learned queries reuse the last one
    torch.testing.assert_close(den(x_t, t, c, kv, 5, hyp), r1)


def test_conditioning_marks_missing_ego_status() -> None:
    torch.manual_seed(0)
    enc = ConditionEncoder(ConditioningConfig(), dim=16)
    ego = torch.tensor([[5.0, 0.1, 0.2, 0.0, 0.01], [5.0, 0.1, float("nan"), 0.0, 0.01]])
    c = enc(ego, torch.tensor([1, 1]))
    assert c.shape == (2, 2, 16) and torch.isfinite(c).all()
    zeroed = enc(torch.nan_to_num(ego), torch.tensor([1, 1]))
    assert not torch.allclose(c[1], zeroed[1])  # "missing" differs from "zero"
    assert not torch.allclose(enc(ego, torch.tensor([0, 2]))[:, 1], c[:, 1])  # the command token
