"""How much of the future only the camera shows: the ego-status MLP against the privileged MLP.

Synthesises a small NAVSIM corpus of the scenario world (`dawn-data synth navsim --scenarios all`),
converts it, indexes 4-frame-history / 8-frame-future windows, trains the ego-status MLP and the
privileged MLP (the same network given the true scenario state at the anchor: light phase and stop
line distance, pedestrians, stopped and joining vehicles; eval/privileged.py) on the train logs and
prints, for the held-out (test) windows of each scenario family and overall, both MLPs' L2@3s
(UniAD convention: the error of the 3.0 s pose) and the gap: how much lower the privileged MLP's
error is, the information a planner can only get from the image.

    python benchmarks/vision_gap.py [--logs 40] [--seconds 20] [--seed 0] [--epochs 300]

The issue's target: the gap is at least 30 % on the light, pedestrian and stopped families.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.synth import get_writer
from dawn_data.windows import build_index
from dawn_model.eval.baselines import EgoStatusMLP, constant_velocity_scenes
from dawn_model.eval.families import GAP_FAMILIES, family_groups, l2_at
from dawn_model.eval.privileged import PrivilegedMLP
from dawn_model.eval.scenes import load_scenes

HISTORY, FUTURE, POSES = 4, 8, 8  # 2 s of history, 4 s of future at 2 Hz (NAVSIM's horizon)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1, help="conversion processes")
    ap.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="build the corpus here and keep it (reused when already there)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as tmp_name:
        root = args.keep or Path(tmp_name)
        t0 = time.perf_counter()
        reuse = args.keep is not None and (root / "ds").exists()  # a corpus kept by an earlier run
        if not reuse:
            writer = get_writer("navsim")
            writer(root / "src", logs=args.logs, seconds=args.seconds, seed=args.seed, scenarios="all")
        t1 = time.perf_counter()
        if not reuse:
            convert("navsim", root / "src", root / "ds", options=ConvertOptions(), workers=args.workers)
        ds = Dataset(root / "ds")
        build_index(ds, HISTORY, FUTURE, 1)
        train = load_scenes(ds, split="train", history=HISTORY, future=FUTURE)
        test = load_scenes(ds, split="test", history=HISTORY, future=FUTURE)
        t2 = time.perf_counter()
        ego = EgoStatusMLP(POSES, history=HISTORY, seed=args.seed)
        ego.fit(train, epochs=args.epochs)
        privileged = PrivilegedMLP(POSES, history=HISTORY, seed=args.seed)
        privileged.fit(train, epochs=args.epochs)
        t3 = time.perf_counter()
        plans = {
            "constant velocity": constant_velocity_scenes(test, POSES),
            "ego-status MLP": ego.predict(test),
            "privileged MLP": privileged.predict(test),
        }

    print(
        f"corpus: {args.logs} NAVSIM logs of {args.seconds:g} s, seed {args.seed}, scenarios all; "
        f"{len(train)} train / {len(test)} test windows (h{HISTORY} f{FUTURE})"
    )
    print(f"time: synth {t1 - t0:.0f} s, convert + index + scenes {t2 - t1:.0f} s, both MLPs {t3 - t2:.0f} s")
    print()
    print("L2@3s (m, UniAD convention) on the test windows")
    print("| family | windows | constant velocity | ego-status MLP | privileged MLP | gap |")
    print("|---|---:|---:|---:|---:|---:|")
    groups = {**family_groups(test), "overall": list(range(len(test)))}
    gaps = {}
    for family, idx in groups.items():
        part = [test[i] for i in idx]
        row = {name: l2_at(p[idx], part) for name, p in plans.items()}
        gaps[family] = 1.0 - row["privileged MLP"] / row["ego-status MLP"]
        mark = " (target >= 30 %)" if family in GAP_FAMILIES else ""
        print(
            f"| {family} | {len(idx)} | {row['constant velocity']:.2f} | {row['ego-status MLP']:.2f} | "
            f"{row['privileged MLP']:.2f} | {100 * gaps[family]:.0f} %{mark} |"
        )
    ok = all(gaps[f] >= 0.30 for f in GAP_FAMILIES if f in gaps)
    print()
    print(f"target (gap >= 30 % on {', '.join(GAP_FAMILIES)}): {'met' if ok else 'missed'}")


if __name__ == "__main__":
    main()
