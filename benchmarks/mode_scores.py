"""Do the mode scores learn? Top-1 vs best-of-M L2 of DAWN trained without and with mode anchors.

Trains two stage-4 variants of a pipeline's DAWN (K = R = the pipeline's rounds) from shared stage 1-3
checkpoints, identical but for the planner's mode scheme:

* before: no anchors, full-schedule diffusion (every mode is noised from the same ground truth, the
  winner-take-all mode is a noise draw: what the paper pipelines did before they took anchors);
* after: per-mode k-means anchors, truncated diffusion (truncation 0.1), refinement from the previous
  hypothesis (what the paper pipelines do now, tagged "not in the paper").

and prints, on the held-out windows, the mean planar L2 over the horizon (and at its end) of the
top-scoring mode (what the planner outputs), of the best of the M modes (an oracle), and the mean over
modes (what a random pick would score). Scores that learn put top-1 near best-of-M, well below the mean.

    python benchmarks/mode_scores.py --pipeline pipelines/demo.toml --data DATASET --shared demo_out \\
        --out /tmp/mode-scores --epochs 8

``--shared`` holds runs/stage1..3 and cache/{encoder,resampler} (``make demo``'s layout); what is missing is
trained there. Runs are resumable, like ``dawn-model ablate --train``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_data.targets import window_targets
from dawn_model.ablate import Variant
from dawn_model.config import load_pipeline
from dawn_model.evaluate import encode_windows, eval_windows, load_dawn, plan_windows
from dawn_model.train.ablation import TrainedAblation

SCHEMES = {
    "before (no anchors)": {
        "denoiser": {"anchors": False, "refine_start": "anchors"},
        "diffusion": {"truncation": 1.0},
    },
    "after (anchors, truncation 0.1)": {
        "denoiser": {"anchors": True, "refine_start": "hypothesis"},
        "diffusion": {"truncation": 0.1},
    },
}


def variant(name: str, overrides: dict, rounds: int, horizon: float) -> Variant:
    key = "modes-" + ("anchors" if overrides["denoiser"]["anchors"] else "no-anchors")
    interaction = {"rounds": rounds, "train_rounds": rounds, "horizon_s": horizon, "interactive": True}
    return Variant(key, name, {**overrides, "interaction": interaction}, "stage3", "resampler")


def l2(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean over poses, last pose) planar L2 in metres: pred (..., H, 3), gt broadcastable."""
    d = np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)
    return d.mean(-1), d[..., -1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pipeline", type=Path, default=Path("pipelines/demo.toml"))
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--shared", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--epochs", type=int, default=None, help="stage-4 epochs of both variants")
    ap.add_argument("--limit", type=int, default=None, help="score an even subset of held-out windows")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    base = load_pipeline(args.pipeline)
    icfg = base.model.interaction
    runner = TrainedAblation(base, args.data, args.out, shared=args.shared, epochs=args.epochs)
    rows = {}
    for name, overrides in SCHEMES.items():
        v = variant(name, overrides, icfg.rounds, icfg.horizon_s)
        start = time.perf_counter()
        run = runner.train_variant(v)
        trained = time.perf_counter() - start
        model, _ = load_dawn(run, torch.device("cpu"))
        cfg = model.cfg
        data = eval_windows(Dataset(args.data), model, limit=args.limit, with_train=False)
        gt = window_targets(
            data.dataset, data.windows, cfg.conditioning.ego_features, cfg.trajectory.poses,
            cfg.conditioning.history_poses,
        ).trajectory  # fmt: skip
        ok = np.isfinite(gt).all(axis=(1, 2))
        z, c = encode_windows(model, data)
        plans = plan_windows(model, z, c, seed=0)
        top_ade, top_fde = l2(plans.trajectory[ok], gt[ok])
        modes_ade, modes_fde = l2(plans.modes[ok], gt[ok][:, None])
        best = modes_ade.argmin(1)
        rows[name] = {
            "top-1 L2 (m)": float(top_ade.mean()),
            "best-of-M L2 (m)": float(modes_ade.min(1).mean()),
            "mean over modes L2 (m)": float(modes_ade.mean()),
            f"top-1 L2@{cfg.trajectory.poses * cfg.trajectory.dt:g}s (m)": float(top_fde.mean()),
            "best-of-M L2@end (m)": float(modes_fde[np.arange(len(best)), best].mean()),
            "top-1 is the best mode (%)": float(100 * (plans.scores[ok].argmax(1) == best).mean()),
            "max score": float(plans.scores[ok].max(1).mean()),
            "windows": int(ok.sum()),
            "train_s": trained,
        }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mode_scores.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    cols = list(next(iter(rows.values())))
    print(
        f"pipeline {base.name}, K = R = {icfg.rounds}, T_w = {icfg.horizon_s:g} s, {cfg.denoiser.modes} modes"
    )
    print("| scheme | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for name, row in rows.items():
        cells = [f"{v:.3f}" if isinstance(v, float) else str(v) for v in row.values()]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
