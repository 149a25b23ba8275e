"""How much of the future only the camera shows: the ego-status MLP against the privileged MLP.

Synthesises a small NAVSIM corpus of the scenario world (`dawn-data synth navsim --scenarios all`),
converts it, indexes 4-frame-history / 8-frame-future windows, trains the ego-status MLP and the
privileged MLP (the same network given the true scenario state at the anchor: light phase and stop
line distance, pedestrians, stopped and joining vehicles; eval/privileged.py) on the train logs and
prints, for the held-out (test) windows of each scenario family and overall, both MLPs' L2@3s
(UniAD convention: the error of the 3.0 s pose) and the gap: how much lower the privileged MLP's
error is, the information a planner can only get from the image; then the light windows split by
what the anchor shows (the nearest light's phase, and whether the ego is waiting or moving).

    python benchmarks/vision_gap.py [--logs 40] [--test-logs N] [--train-logs N] [--seconds 20]
        [--seed 0] [--epochs 300] [--ensemble N] [--dataset PATH [--future 12]] [--blank-images]

`--ensemble N` trains each MLP with N seeds (seed, seed + 1, ...) and scores the mean of their plans,
printing the single seeds' range beside it: how much of a gap is the MLPs' training noise.
`--dataset` scores an existing converted scenario dataset instead of synthesising one (e.g.
`demo_out/datasets/navsim`, indexed by `make demo` with 12 future frames: `--future 12`).
`--test-logs N` holds out the last N logs (default: a quarter), as `make demo` holds out 30 of its 60;
`--train-logs N` trains the MLPs on the first N training logs only (in log order, so that the
families stay balanced), so that one held-out set measures the gap for several training-set sizes.
`--blank-images` writes black camera frames instead of rendering them: neither MLP reads a pixel,
so the figures are the same and a corpus ten times the demo's (`--logs 400`, where each family has
80 logs instead of 8) takes minutes; the synthesis then runs in this one process.

The issue's target: the gap is at least 30 % on the light, pedestrian and stopped families.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset, windows_filename
from dawn_data.synth import get_writer, render
from dawn_data.windows import build_index
from dawn_model.eval.baselines import EgoStatusMLP, constant_velocity_scenes
from dawn_model.eval.families import GAP_FAMILIES, family_groups, l2_at
from dawn_model.eval.privileged import SCENARIO_FEATURES, PrivilegedMLP, scenario_state
from dawn_model.eval.scenes import load_scenes

HISTORY, FUTURE, POSES = 4, 8, 8  # 2 s of history, 4 s of future at 2 Hz (NAVSIM's horizon)


def _blank(log, i: int, camera, yaw_offset: float = 0.0) -> np.ndarray:
    """A black frame of the camera's size, in place of ``render.render``."""
    return np.zeros((camera.height, camera.width, 3), dtype=np.uint8)


def light_phase(scene) -> str:
    """What the anchor shows of a light window's nearest stop line ahead (the one the privileged MLP
    reads), and whether the ego waits."""
    f = dict(zip(SCENARIO_FEATURES, scenario_state(scene)))
    if not f["light_present"]:
        return "none ahead"
    red, flashing, amber = f["light_red"], f["light_flashing"], f["light_amber"]
    phase = "red" if red else "flashing green" if flashing else "amber" if amber else "steady green"
    stopped = float(np.hypot(*scene.velocity)) < 0.5
    return f"{phase}, {'waiting' if stopped else 'moving'}"


def first_logs(scenes: list, n: int) -> list:
    """The scenes of the first ``n`` logs in log-id order (a synthetic log's id starts with its capture
    time, which grows with its index, so the families, which take the logs in turn, stay balanced)."""
    logs = sorted({s.log_id for s in scenes})
    if not 0 < n <= len(logs):
        raise SystemExit(f"--train-logs {n}: the corpus has {len(logs)} training logs")
    keep = set(logs[:n])
    return [s for s in scenes if s.log_id in keep]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=40)
    ap.add_argument("--test-logs", type=int, default=None, help="held-out logs: the last N (default: 1/4)")
    ap.add_argument("--train-logs", type=int, default=None, help="train on the first N training logs only")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1, help="synthesis and conversion processes")
    ap.add_argument("--ensemble", type=int, default=1, help="seeds per MLP, their plans averaged")
    ap.add_argument("--dataset", type=Path, default=None, help="an existing scenario dataset to score")
    ap.add_argument("--future", type=int, default=FUTURE, help="future frames of the windows (index)")
    ap.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="build the corpus here and keep it (reused when already there)",
    )
    ap.add_argument(
        "--blank-images",
        action="store_true",
        help="black camera frames instead of rendered ones (the MLPs read no pixels): large corpora fast",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    synth_workers = args.workers
    if args.blank_images:
        render.render = _blank  # worker processes would import the real renderer: render here
        synth_workers = 1

    with tempfile.TemporaryDirectory() as tmp_name:
        root = args.keep or Path(tmp_name)
        t0 = time.perf_counter()
        # a dataset given, or a corpus kept by an earlier run
        reuse = args.dataset is not None or (args.keep is not None and (root / "ds").exists())
        if not reuse:
            writer = get_writer("navsim")
            writer(
                root / "src",
                logs=args.logs,
                seconds=args.seconds,
                seed=args.seed,
                scenarios="all",
                test_logs=args.test_logs,
                workers=synth_workers,
            )
        t1 = time.perf_counter()
        if not reuse:
            convert("navsim", root / "src", root / "ds", options=ConvertOptions(), workers=args.workers)
        ds = Dataset(args.dataset or root / "ds")
        if not (ds.root / "index" / windows_filename(HISTORY, args.future, 1)).exists():
            build_index(ds, HISTORY, args.future, 1)
        train = load_scenes(ds, split="train", history=HISTORY, future=args.future)
        if args.train_logs is not None:
            train = first_logs(train, args.train_logs)
        test = load_scenes(ds, split="test", history=HISTORY, future=args.future)
        t2 = time.perf_counter()
        seeds = range(args.seed, args.seed + args.ensemble)
        single: dict[str, list[np.ndarray]] = {"ego-status MLP": [], "privileged MLP": []}
        for s in seeds:
            for name, cls in (("ego-status MLP", EgoStatusMLP), ("privileged MLP", PrivilegedMLP)):
                mlp = cls(POSES, history=HISTORY, seed=s)
                mlp.fit(train, epochs=args.epochs)
                single[name].append(mlp.predict(test))
        t3 = time.perf_counter()
        plans = {
            "constant velocity": constant_velocity_scenes(test, POSES),
            **{name: np.mean(p, axis=0) for name, p in single.items()},
        }

    corpus = (
        f"dataset {args.dataset}"
        if args.dataset is not None
        else f"{args.logs} NAVSIM logs of {args.seconds:g} s, seed {args.seed}, scenarios all"
        + (", blank images" if args.blank_images else "")
        + (f", MLPs trained on the first {args.train_logs} training logs" if args.train_logs else "")
    )
    each = f"mean plan of {args.ensemble} seeds per MLP" if args.ensemble > 1 else f"MLP seed {args.seed}"
    print(
        f"corpus: {corpus}; {len(train)} train / {len(test)} test windows (h{HISTORY} f{args.future}); {each}"
    )
    print(f"time: synth {t1 - t0:.0f} s, convert + index + scenes {t2 - t1:.0f} s, MLPs {t3 - t2:.0f} s")
    print()
    print("L2@3s (m, UniAD convention) on the test windows")
    spread = args.ensemble > 1
    extra = " ego-status MLP, single seeds | privileged MLP, single seeds |" if spread else ""
    print(f"| family | windows | constant velocity | ego-status MLP | privileged MLP | gap |{extra}")
    print("|---|---:|---:|---:|---:|---:|" + ("---:|---:|" if spread else ""))
    groups = {**family_groups(test), "overall": list(range(len(test)))}
    gaps = {}
    for family, idx in groups.items():
        part = [test[i] for i in idx]
        row = {name: l2_at(p[idx], part) for name, p in plans.items()}
        gaps[family] = 1.0 - row["privileged MLP"] / row["ego-status MLP"]
        mark = " (target >= 30 %)" if family in GAP_FAMILIES else ""
        ranges = ""
        if spread:
            for name in single:
                values = [l2_at(p[idx], part) for p in single[name]]
                ranges += f" {min(values):.2f}-{max(values):.2f} |"
        print(
            f"| {family} | {len(idx)} | {row['constant velocity']:.2f} | {row['ego-status MLP']:.2f} | "
            f"{row['privileged MLP']:.2f} | {100 * gaps[family]:.1f} %{mark} |{ranges}"
        )
    ok = all(gaps[f] >= 0.30 for f in GAP_FAMILIES if f in gaps)
    print()
    print(f"target (gap >= 30 % on {', '.join(GAP_FAMILIES)}): {'met' if ok else 'missed'}")
    light = groups.get("light", [])
    if light:
        print()
        print("light windows by what the anchor shows of the nearest stop line ahead (L2@3s, m)")
        print("| light | windows | ego-status MLP | privileged MLP | gap |")
        print("|---|---:|---:|---:|---:|")
        by_phase: dict[str, list[int]] = {}
        for i in light:
            by_phase.setdefault(light_phase(test[i]), []).append(i)
        for phase, idx in sorted(by_phase.items()):
            part = [test[i] for i in idx]
            e, p = l2_at(plans["ego-status MLP"][idx], part), l2_at(plans["privileged MLP"][idx], part)
            print(f"| {phase} | {len(idx)} | {e:.2f} | {p:.2f} | {100 * (1.0 - p / e):.0f} % |")


if __name__ == "__main__":
    main()
