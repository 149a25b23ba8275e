"""Quality and latency of a trained DAWN by the solver steps of its refinements ([model.diffusion]
refine_steps), beside the run-to-run noise of the diffusion sampling.

Every setting plans the same held-out windows (encoded once) with several seeds of the solver noise; the
seed is the only thing that varies between two runs of one setting, so the spread over seeds is the
run-to-run noise a setting's difference has to be read against. Printed per setting: PDMS (NAVSIM
protocol) and L2@3s (nuScenes protocol), mean, standard deviation and range over the seeds, and the median
latency of one plan at batch 1 (clip encoding included) at the trained K and at K = 0.

    python benchmarks/refine_steps.py --checkpoint RUN [RUN ...] --data DATASET [--steps 0,1,2,3] \\
        [--seeds 0,1,2,3,4]

Steps 0 is refine_steps = 0: every refinement takes sample_steps (the default where a pipeline sets no
refine_steps), whatever the checkpoint's own setting.

Several checkpoints (the same recipe trained with other `[stage4] seed`s) add the noise of training: the
figures above for each, then per setting the mean and spread of the runs' means, and the paired
difference from the first setting per run against the spread of the first setting over the runs. A
difference inside the training noise is one that another `make demo` run would not reproduce.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_model.evaluate import encode_windows, eval_windows, load_dawn, plan_latency_ms, plan_windows, score

METRICS = {"navsim": "PDMS", "nuscenes": "uniad/L2@3s"}  # L2@3s: the error of the 3.0 s pose (m)


def spread(values: list[float]) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):7.3f} ± {sd:5.3f} [{min(values):7.3f}, {max(values):7.3f}]"


def paired_difference(values: list[float], base: list[float]) -> tuple[float, float, float]:
    """values - base pair by pair: (mean, standard deviation), and the range of base (its noise)."""
    d = np.subtract(values, base)
    return float(d.mean()), float(d.std(ddof=1)), max(base) - min(base)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--checkpoint",
        type=Path,
        nargs="+",
        required=True,
        help="stage-4 runs or checkpoints; several: the same recipe trained with other seeds",
    )
    ap.add_argument("--data", type=Path, required=True, help="unified dataset with its window index")
    ap.add_argument("--split", default="val,test")
    ap.add_argument("--steps", default="0,1,2,3", help="refine_steps values (0: sample_steps)")
    ap.add_argument("--seeds", default="0,1,2,3,4", help="seeds of the solver noise")
    ap.add_argument("--latency-repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = [int(s) for s in args.steps.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    splits = [s.strip() for s in args.split.split(",") if s.strip()]
    means: dict[int, dict[str, list[float]]] = {s: {m: [] for m in METRICS.values()} for s in steps}
    for checkpoint in args.checkpoint:
        values = measure(checkpoint, args.data, splits, steps, seeds, args.latency_repeats)
        for s in steps:
            for metric in METRICS.values():
                means[s][metric].append(statistics.mean(values[s][metric]))
    if len(args.checkpoint) > 1:
        training_noise(means, steps)


def measure(
    checkpoint: Path, dataset: Path, splits: list[str], steps: list[int], seeds: list[int], repeats: int
) -> dict[int, dict[str, list[float]]]:
    """One checkpoint's metrics per setting and solver seed (and its latencies); prints them."""
    model, path = load_dawn(checkpoint, torch.device("cpu"))
    rounds = model.cfg.interaction.rounds
    print(
        f"checkpoint {path}: sample_steps {model.cfg.diffusion.sample_steps}, K = {rounds}; "
        f"torch threads {torch.get_num_threads()}, load {os.getloadavg()[0]:.1f}"
    )
    ds = Dataset(dataset)
    data = {
        protocol: eval_windows(ds, model, splits, partial_futures=protocol == "nuscenes")
        for protocol in METRICS
    }
    encoded = {protocol: encode_windows(model, windows) for protocol, windows in data.items()}
    print(", ".join(f"{p}: {len(w)} windows" for p, w in data.items()))
    values: dict[int, dict[str, list[float]]] = {}
    for s in steps:
        model.set_refine_steps(s)
        values[s] = {}
        for protocol, metric in METRICS.items():
            z, c = encoded[protocol]
            runs = []
            for seed in seeds:
                plan = plan_windows(model, z, c, seed=seed).trajectory
                runs.append(float(score(protocol, {"DAWN": plan}, data[protocol].scenes)["DAWN"][metric]))
            values[s][metric] = runs
        lat = data["navsim"]
        values[s]["K"] = [plan_latency_ms(model, lat, repeats=repeats)]
        values[s]["K=0"] = [plan_latency_ms(model, lat, repeats=repeats, rounds=0)]
        label = f"{s}" if s else f"0 ({model.cfg.diffusion.sample_steps})"
        pdms, l2 = spread(values[s]["PDMS"]), spread(values[s]["uniad/L2@3s"])
        print(
            f"refine_steps {label:>5}: PDMS {pdms}  L2@3s {l2}  "
            f"plan K={rounds} {values[s]['K'][0]:6.1f} ms, K=0 {values[s]['K=0'][0]:6.1f} ms "
            f"({values[s]['K'][0] / values[s]['K=0'][0]:.2f}x)",
            flush=True,
        )
    base = steps[0]
    print(f"difference of the means from refine_steps {base}, against the seed-to-seed spread of {base}:")
    for s in steps[1:]:
        cells = []
        for metric in METRICS.values():
            # same seed, same proposal: the mean paired difference is the difference of the means
            diff, sd, noise = paired_difference(values[s][metric], values[base][metric])
            cells.append(
                f"{metric} {diff:+.3f} (paired per seed {diff:+.3f} ± {sd:.3f}; range of {base}: {noise:.3f})"
            )
        print(f"  refine_steps {s}: " + "; ".join(cells))
    return values


def training_noise(means: dict[int, dict[str, list[float]]], steps: list[int]) -> None:
    """Per setting the spread of the runs' means; the paired difference from the first setting per run."""
    base = steps[0]
    runs = len(means[base]["PDMS"])
    print(f"over {runs} trained runs (each value the run's mean over the solver seeds):")
    for s in steps:
        cells = "  ".join(f"{metric} {spread(means[s][metric])}" for metric in METRICS.values())
        print(f"  refine_steps {s}: {cells}")
    for s in steps[1:]:
        cells = []
        for metric in METRICS.values():
            diff, sd, noise = paired_difference(means[s][metric], means[base][metric])
            cells.append(
                f"{metric} paired per run {diff:+.3f} ± {sd:.3f} (range of {base} over the runs: {noise:.3f})"
            )
        print(f"  refine_steps {s} - {base}: " + "; ".join(cells))


if __name__ == "__main__":
    main()
