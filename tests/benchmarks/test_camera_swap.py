"""The camera-swap benchmark hands every window the latent world of a window of another log."""

from __future__ import annotations

import pytest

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
