"""The camera-swap benchmark hands every window the latent world of a window of another log."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dawn_model.evaluate import Plans
from tests.fixtures.benchmark_scripts import load_benchmark

swap = load_benchmark("camera_swap")


@pytest.mark.parametrize("sizes", [(3, 3), (2, 1, 1), (25, 25, 25, 25), (1, 1), (4, 1, 2, 1)])
def test_every_window_gets_a_window_of_another_log(sizes: tuple[int, ...]) -> None:
    logs = [f"log{i}" for i, n in enumerate(sizes) for _ in range(n)]
    for seed in range(5):
        order = swap.other_log_order(logs, seed)
        assert sorted(order.tolist()) == list(range(len(logs)))  # a permutation: every z used once
        assert all(logs[j] != logs[i] for i, j in enumerate(order))


@pytest.mark.parametrize("logs", [["a", "a", "a"], ["a", "a", "a", "b", "c"]])
def test_a_log_with_more_than_half_the_windows_is_refused(logs: list[str]) -> None:
    with pytest.raises(SystemExit, match="more than half"):
        swap.other_log_order(logs)


def test_mode_errors_split_the_plan_into_what_the_modes_offer_and_what_the_scores_pick() -> None:
    """Two windows, two modes, recorded pose at 3 s (6th pose at 0.5 s) = (10, 0) for both."""
    future = np.zeros((8, 3))
    future[5, :2] = (10.0, 0.0)
    scenes = [SimpleNamespace(dt=0.5, future=future), SimpleNamespace(dt=0.5, future=future)]
    modes = np.zeros((2, 2, 8, 3))
    modes[:, 0, 5, :2] = (10.0, 1.0)  # mode 0: 1 m off
    modes[:, 1, 5, :2] = (10.0, 3.0)  # mode 1: 3 m off
    scores = np.array([[0.75, 0.25], [0.25, 0.75]])  # window 0 picks the good mode, window 1 the bad
    plans = Plans(modes[np.arange(2), scores.argmax(1)], modes, scores, [])
    out = swap.mode_errors(plans, scenes, {"all": [0, 1], "first": [0]})
    top, best, weighted, uniform, hit = out["all"]
    assert top == pytest.approx((1.0 + 3.0) / 2)
    assert best == pytest.approx(1.0)
    assert weighted == pytest.approx((1.5 + 2.5) / 2)  # y of the weighted mean: 1.5 and 2.5
    assert uniform == pytest.approx(2.0)
    assert hit == pytest.approx(0.5)
    assert out["first"] == pytest.approx((1.0, 1.0, 1.5, 2.0, 1.0))
