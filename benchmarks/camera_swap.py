"""Does a trained DAWN read its camera? Its plans with each window's own latent world against another's.

DAWN sees the image only through the context latents z. If its plans hardly move when z comes from a
different window, the camera does not steer it, whatever the planning metrics say. On the held-out
windows this script plans with:

* `own z`: each window's own context, as `dawn-model eval` plans;
* `own z, solver seed 1`: the same with other solver noise: how far plans move for no reason;
* `z of another log`: every window given the z of a window of another held-out log (the ego status,
  the command and everything else its own);
* `mean z`: every window given the mean of all windows' z.

It prints L2@3s (UniAD convention: the value at 3 s, m) overall and per scenario family for each,
and how far each variant's plan at 3 s lies from the own-z plan (mean L2, m). A second table splits
the own-z plan's error into what the modes offer and what the scores pick: the top-scoring mode (the
plan), the best of the M modes at 3 s (an oracle), the score-weighted mean of the modes, the plain
mean over modes (a random pick), and how often the top-scoring mode is the best one.

    python benchmarks/camera_swap.py --checkpoint demo_out/runs/stage4 --data demo_out/datasets/navsim
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_model.eval.families import family_groups, l2_at, recorded_position_at
from dawn_model.evaluate import Plans, encode_windows, eval_windows, load_dawn, plan_windows


def other_log_order(log_ids: list[str], seed: int = 0) -> np.ndarray:
    """A permutation p of the windows with log_ids[p[i]] != log_ids[i] for every i.

    Windows grouped by log (logs and windows within them in random order) are each paired with the
    window as many places on as the largest log has windows: never its own log while no log holds more
    than half the windows, which is when such a permutation exists at all."""
    logs = np.array(log_ids)
    names, counts = np.unique(logs, return_counts=True)
    if counts.max() * 2 > len(logs):
        raise SystemExit(
            f"log {names[counts.argmax()]} holds {counts.max()} of {len(logs)} windows: more than half, so "
            "its windows cannot all be given another log's latent world"
        )
    rng = np.random.default_rng(seed)
    rank = {name: r for r, name in enumerate(rng.permutation(names))}
    grouped = sorted(rng.permutation(len(logs)), key=lambda i: rank[logs[i]])  # stable: random within logs
    order = np.empty(len(logs), dtype=np.int64)
    shift = int(counts.max())
    for k, i in enumerate(grouped):
        order[i] = grouped[(k + shift) % len(logs)]
    return order


def _moved(a: np.ndarray, b: np.ndarray, dt: float) -> float:
    k = int(round(3.0 / dt)) - 1
    return float(np.linalg.norm(a[:, k, :2] - b[:, k, :2], axis=-1).mean())


def mode_errors(plans: Plans, scenes: list, groups: dict[str, list[int]]) -> dict[str, tuple[float, ...]]:
    """Per group: mean L2 at 3 s of the top-scoring mode, of the best mode, of the score-weighted mean
    of the modes and averaged over the modes, and the share of windows whose top mode is the best."""
    k, gt = recorded_position_at(scenes, 3.0)
    at = plans.modes[:, :, k, :2]  # (N, M, 2)
    err = np.linalg.norm(at - gt[:, None], axis=-1)  # (N, M)
    top_mode = plans.scores.argmax(axis=1)
    top = err[np.arange(len(err)), top_mode]
    weighted = np.linalg.norm((plans.scores[:, :, None] * at).sum(axis=1) - gt, axis=-1)
    hit = (top_mode == err.argmin(axis=1)).astype(float)
    out = {}
    for g, idx in groups.items():
        rows = [i for i in idx if np.isfinite(gt[i]).all()]
        out[g] = tuple(
            float(np.mean(v[rows])) for v in (top, err.min(axis=1), weighted, err.mean(axis=1), hit)
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True, help="a trained stage-4 run or checkpoint")
    ap.add_argument("--data", type=Path, required=True, help="the dataset its held-out windows come from")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    model, _ = load_dawn(args.checkpoint, torch.device("cpu"))
    data = eval_windows(Dataset(args.data), model, with_train=False)
    z, c = encode_windows(model, data)
    order = other_log_order(data.windows["log_id"].to_list())
    plans = {"own z": plan_windows(model, z, c)}
    variants = {
        "own z": plans["own z"].trajectory,
        "own z, solver seed 1": plan_windows(model, z, c, seed=1).trajectory,
        "z of another log": plan_windows(model, z[torch.from_numpy(order)], c).trajectory,
        "mean z": plan_windows(model, z.mean(dim=0, keepdim=True).expand_as(z).contiguous(), c).trajectory,
    }
    scenes = data.scenes
    groups = {"all": list(range(len(scenes))), **family_groups(scenes)}
    dt = scenes[0].dt
    print(f"{args.checkpoint} on {len(scenes)} held-out windows of {args.data}\n")
    print("L2@3s (m) by family, and the mean distance (m) of each plan at 3 s from the own-z plan:\n")
    print("| plan with | " + " | ".join(f"{g} ({len(i)})" for g, i in groups.items()) + " | moved at 3 s |")
    print("|---|" + "---:|" * (len(groups) + 1))
    own = variants["own z"]
    for name, plan in variants.items():
        cells = [f"{l2_at(plan[idx], [scenes[i] for i in idx]):.2f}" for idx in groups.values()]
        print(f"| {name} | " + " | ".join(cells) + f" | {_moved(plan, own, dt):.2f} |")
    print("\nThe own-z plan's modes, L2@3s (m) by family:\n")
    print("| family | top-scoring mode | best of M | score-weighted mean | mean over modes | top = best |")
    print("|---|---:|---:|---:|---:|---:|")
    for g, values in mode_errors(plans["own z"], scenes, groups).items():
        print(f"| {g} ({len(groups[g])}) | " + " | ".join(f"{v:.2f}" for v in values) + " |")
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
