"""The bench's arithmetic count: what the interaction ratio would be at one rate per FLOP."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
import torch.nn.functional as F

from dawn_model.bench import Timing, arithmetic_ratio, plan_mflops
from tests.fixtures.model_support import inputs, one_torch_thread, tiny_model


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def test_plan_mflops_counts_products_and_cpu_attention_exactly() -> None:
    model = tiny_model()
    x, w = torch.randn(3, 5, 8), torch.randn(12, 8)
    assert plan_mflops(model, lambda: F.linear(x, w)) == pytest.approx(2 * 15 * 8 * 12 / 1e6)
    q, k = torch.randn(2, 4, 6, 16), torch.randn(2, 4, 10, 16)
    # q k^T and the weighted sum of v: two products of 2 * 4 * 6 * 10 * 16 multiply-adds
    assert plan_mflops(model, lambda: F.scaled_dot_product_attention(q, k, k)) == pytest.approx(
        2 * 2 * (2 * 4 * 6 * 10 * 16) / 1e6
    )


def test_every_round_adds_the_same_arithmetic_and_gradients_come_back() -> None:
    model = tiny_model()
    model.action_head.pose.weight.requires_grad_(False)  # one frozen weight must stay frozen
    x = inputs(model, batch=1)

    def plan(k: int) -> float:
        return plan_mflops(model, lambda: model.plan(x["video"], x["ego_status"], x["command"], rounds=k))

    counts = [plan(k) for k in range(4)]
    steps = [b - a for a, b in zip(counts, counts[1:])]
    assert steps[0] > 0 and steps == pytest.approx([steps[0]] * 3, rel=1e-9)
    assert counts[0] > 0
    assert not model.action_head.pose.weight.requires_grad
    assert all(p.requires_grad for n, p in model.named_parameters() if n != "action_head.pose.weight")


def test_arithmetic_ratio_and_rates() -> None:
    rows = [
        Timing("encoder", 1.0, 1.0, 3),
        Timing("plan K=4", 20.0, 19.0, 3, rounds=4, mflops=900.0),
        Timing("plan K=0", 10.0, 9.0, 3, rounds=0, mflops=500.0),
    ]
    ratio, proposal_rate, rounds_rate = arithmetic_ratio(rows)
    assert ratio == pytest.approx(1.8)
    assert proposal_rate == pytest.approx(50.0)  # 500 MFLOP in 10 ms
    assert rounds_rate == pytest.approx(40.0)  # 400 MFLOP in 10 ms
    assert arithmetic_ratio(rows[:2]) is None
