"""Metrics per scenario family, and the information gap between the ego-status and privileged MLPs.

A window's family is its anchor frame's `scenario` column (schemas/frames.json): what the ego
deals with at the anchor in a synthetic scenario corpus (straight, bend, light, pedestrian,
stopped, cutin), null elsewhere. `Scene.family` carries it; windows without one are left out of
the per-family tables (they still count overall).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from dawn_data.synth.scenarios import WINDOW_FAMILIES
from dawn_model.eval.nuscenes_metrics import l2_errors
from dawn_model.eval.scenes import Scene

GAP_FAMILIES = ("light", "pedestrian", "stopped")  # where the image must tell what comes next
L2_3S = "L2@3s (m)"


def family_groups(scenes: Sequence[Scene]) -> dict[str, list[int]]:
    """family -> indices of its scenes, families in WINDOW_FAMILIES order (then any other, sorted)."""
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(scenes):
        if s.family is not None:
            groups.setdefault(s.family, []).append(i)
    order = [f for f in WINDOW_FAMILIES if f in groups] + sorted(set(groups) - set(WINDOW_FAMILIES))
    return {f: groups[f] for f in order}


def recorded_position_at(scenes: Sequence[Scene], seconds: float) -> tuple[int, np.ndarray]:
    """The future pose index of `seconds` and each window's recorded (x, y) there, (B, 2); NaN where a
    window's recorded future is shorter."""
    k = int(round(seconds / scenes[0].dt)) - 1
    return k, np.array([s.future[k, :2] if len(s.future) > k else (np.nan, np.nan) for s in scenes])


def l2_at(pred: np.ndarray, scenes: Sequence[Scene], seconds: float = 3.0) -> float:
    """Mean L2 (m) between planned and recorded positions at `seconds` (UniAD: the value at t), over
    the windows that have that future pose."""
    if not scenes:
        return float("nan")
    k, gt = recorded_position_at(scenes, seconds)
    err = l2_errors(np.asarray(pred)[:, k], gt)
    return float(np.nanmean(err)) if np.isfinite(err).any() else float("nan")


def per_family(
    score: Callable[[dict[str, np.ndarray], list[Scene]], dict[str, dict[str, float]]],
    plans: Mapping[str, np.ndarray],
    scenes: Sequence[Scene],
) -> dict[str, dict[str, dict[str, float]]]:
    """{family: {method: {metric: value}}}: `score` on each family's windows, with L2@3s and the
    window count added."""
    out = {}
    for family, idx in family_groups(scenes).items():
        part = [scenes[i] for i in idx]
        sub = {name: np.asarray(p)[idx] for name, p in plans.items()}
        try:
            rows = score(sub, part)
        except ValueError:  # e.g. no window of the family has the whole future the protocol needs
            rows = {name: {} for name in sub}
        for name, p in sub.items():
            rows[name] = {"windows": float(len(idx)), L2_3S: l2_at(p, part), **rows[name]}
        out[family] = rows
    return out


def information_gap(
    by_family: Mapping[str, Mapping[str, Mapping[str, float]]], ego: str, privileged: str
) -> dict:
    """family -> how much lower the privileged MLP's L2@3s is than the ego-status MLP's (fraction)."""
    gaps = {}
    for family, rows in by_family.items():
        if ego in rows and privileged in rows:
            e, p = rows[ego][L2_3S], rows[privileged][L2_3S]
            gaps[family] = float(1.0 - p / e) if e > 0 else float("nan")
    return gaps
