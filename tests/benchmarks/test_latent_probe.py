"""The latent probe's scores: its metrics, and that no probe is scored on a log it was trained on."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from tests.fixtures.benchmark_scripts import load_benchmark

probe = load_benchmark("latent_probe")


def _logs(n_logs: int = 20, per_log: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(groups, y): every log's windows share one random label (balanced over logs)."""
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(n_logs), per_log).astype(str)
    label_of_log = rng.permutation(np.arange(n_logs) % 2).astype(float)
    return groups, np.repeat(label_of_log, per_log)


def test_metrics_on_hand_made_scores() -> None:
    y = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    score = np.array([2.0, -1.0, -3.0, 0.5, -0.5])
    assert probe.balanced_accuracy(y, score) == pytest.approx(0.5 * (1 / 2 + 2 / 3))
    # positive 2.0 beats all three negatives; -1.0 beats only -3.0
    assert probe.roc_auc(y, score) == pytest.approx((3 + 1) / 6)
    assert probe.roc_auc(np.array([1.0, 0.0]), np.array([0.0, 0.0])) == 0.5


def test_linear_probe_cannot_score_a_log_it_was_trained_on() -> None:
    """A feature naming the log lets a probe memorise each log's label: in a log it trained on it would
    be right every time, so out of fold it must be at chance. The label plus noise is the control."""
    groups, y = _logs()
    rng = np.random.default_rng(1)
    log_ids = np.unique(groups, return_inverse=True)[1]
    names_log = np.eye(20)[log_ids] + 0.01 * rng.standard_normal((len(y), 20))
    leak = probe.out_of_fold(names_log.astype(np.float32), y, groups)
    assert probe.balanced_accuracy(y, leak) < 0.75
    reads_label = (y[:, None] + 0.3 * rng.standard_normal((len(y), 4))).astype(np.float32)
    honest = probe.out_of_fold(reads_label, y, groups)
    assert probe.balanced_accuracy(y, honest) > 0.95 and probe.roc_auc(y, honest) > 0.95


def test_token_reader_finds_a_fact_one_token_holds_and_not_a_log_name() -> None:
    """One token of each positive window stands out on one channel, a different token each time: the
    reader finds it out of fold. A code of the log in one token lets it memorise logs, worth nothing
    on logs it did not train on."""
    groups, y = _logs(n_logs=40)
    rng = np.random.default_rng(2)
    n, tokens, dim = len(y), 12, 6
    reader = partial(probe.TokenReader, tokens, dim)
    x = rng.standard_normal((n, tokens, dim)).astype(np.float32)
    x[np.arange(n), rng.integers(0, tokens, n), 0] += 6.0 * y
    honest = probe.reader_out_of_fold(reader, (probe.standardise(x),), y, groups, epochs=10)
    assert probe.balanced_accuracy(y, honest) > 0.9
    log_ids = np.unique(groups, return_inverse=True)[1]
    names = rng.standard_normal((n, tokens, dim)).astype(np.float32)
    names[:, 0, :] = 3.0 * rng.standard_normal((40, dim))[log_ids]  # a code of the log in token 0
    leak = probe.reader_out_of_fold(reader, (probe.standardise(names),), y, groups, epochs=10)
    assert probe.balanced_accuracy(y, leak) < 0.75


def test_standardise_is_per_channel_over_windows_and_tokens() -> None:
    x = np.random.default_rng(3).standard_normal((50, 7, 3)) * np.array([1.0, 10.0, 0.1]) + 5.0
    out = probe.standardise(x)
    assert out.shape == x.shape and out.dtype == np.float32
    np.testing.assert_allclose(out.reshape(-1, 3).mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(out.reshape(-1, 3).std(axis=0), 1.0, atol=1e-4)
