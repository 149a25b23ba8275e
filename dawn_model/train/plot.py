"""``plot-run``: the loss curves of a training run (its metrics.jsonl) drawn to a PNG."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dawn_data.errors import DawnDataError
from dawn_model.train.logging import METRICS_FILE, read_metrics

# per-step keys that are not losses
NOT_LOSSES = {"step", "epoch", "lr", "momentum", "samples_per_s", "step_time_s", "grad_norm"}
# a loss's control (LOSS + CONTROL, e.g. stage 2's reconstruction_mean_baseline) is drawn in LOSS's panel
CONTROL = "_mean_baseline"


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (the first points average what exists so far)."""
    if window <= 1 or len(values) == 0:
        return values
    c = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def loss_series(run: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (steps, values) of every loss-like metric of a run."""
    records = read_metrics(run)
    if not records:
        raise DawnDataError(Path(run) / METRICS_FILE, "no metrics recorded (is this a training run?)")
    names = sorted({k for r in records for k, v in r.items() if isinstance(v, (int, float))} - NOT_LOSSES)
    series = {}
    for name in names:
        pts = [(r["step"], r[name]) for r in records if isinstance(r.get(name), (int, float))]
        pts = [(s, v) for s, v in pts if math.isfinite(v)]
        if pts:
            steps, values = zip(*pts)
            series[name] = (np.asarray(steps), np.asarray(values, dtype=np.float64))
    return series


def plot_run(run: str | Path, out: str | Path | None = None, smoothing: int = 0) -> Path:
    """Draw every loss of ``run`` (one panel each, plus the learning rate) to ``out`` (default
    RUN/losses.png); returns the path written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    series = loss_series(run)
    records = read_metrics(run)
    lr = [(r["step"], r["lr"]) for r in records if "lr" in r]
    controls = {n[: -len(CONTROL)]: n for n in series if n.endswith(CONTROL) and n[: -len(CONTROL)] in series}
    names = [n for n in series if n not in controls.values()]
    names = ["loss"] + [n for n in names if n != "loss"] if "loss" in names else names
    panels = len(names) + (1 if lr else 0)
    cols = min(3, panels)
    rows = math.ceil(panels / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    window = smoothing or max(1, len(records) // 50)
    for ax, name in zip(axes.flat, names):
        steps, values = series[name]
        ax.plot(steps, values, color="0.75", linewidth=0.8, label="per step")
        if window > 1:
            ax.plot(steps, smooth(values, window), color="C0", linewidth=1.5, label=f"mean of {window}")
        if name in controls:  # what the loss is when the model ignores its input
            c_steps, c_values = series[controls[name]]
            control = smooth(c_values, window)
            ax.plot(c_steps, control, "--", color="C3", linewidth=1.2, label="mean-window control")
        if window > 1 or name in controls:
            ax.legend(fontsize=7)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        if values.min() > 0 and values.max() / values.min() > 30:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    if lr:
        ax = axes.flat[len(names)]
        steps, values = zip(*lr)
        ax.plot(steps, values, color="C1")
        ax.set_title("learning rate", fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[panels:]:
        ax.axis("off")
    fig.suptitle(run.name, fontsize=11)
    fig.tight_layout()
    out = Path(out) if out is not None else run / "losses.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out
