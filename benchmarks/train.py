"""Training throughput: stage 4 from the latent cache vs. recomputing encoder + resampler online, and
the stage-1 video loader in clips/s.

Builds a small synthetic nuScenes corpus at the pipeline's image size, runs stages 1-3 for a few steps to
get checkpoints, caches resampler latents, then times stage 4 twice on the same windows: reading z and
z_target from the memory-mapped cache, and encoding every window's history + future clips with the frozen
student and EMA teacher at every step (what the cache saves). The video loader is timed through a
DataLoader with 0, 1 and 2 workers against reopening the video for every clip.

    python benchmarks/train.py [--pipeline pipelines/demo.toml] [--logs 2] [--seconds 20] [--steps 6]

On a shared machine pass --threads 1: small models lose far more to oversubscribed cores than they gain.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.synth import get_writer
from dawn_data.window_dataset import WindowDataset, WindowLoader
from dawn_data.windows import build_index, find_windows
from dawn_model.config import load_pipeline
from dawn_model.train.cache_latents import build_cache
from dawn_model.train.cli import run_stage
from dawn_model.train.distributed import DistEnv, ShardedBatchSampler
from dawn_model.train.logging import read_metrics


def steady_rate(run: Path, batch: int) -> tuple[float, float]:
    """(steps/s, samples/s): median over the steps after the first (which includes start-up)."""
    times = [r["step_time_s"] for r in read_metrics(run)][1:]
    step = float(np.median(times))
    return 1.0 / step, batch / step


def loader_rate(dataset: Dataset, history: int, future: int, workers: int, batch: int, clips: int) -> float:
    """Stage 1's loader: WindowDataset's clips through the training loop's WindowLoader."""
    data = WindowDataset(dataset.root, history, future, fields=["clip"])
    steps = max(1, clips // batch)
    sampler = ShardedBatchSampler(len(data), batch, 0, DistEnv(), steps)
    loader = WindowLoader(
        data, batch_sampler=sampler, num_workers=workers, prefetch_factor=4 if workers else None
    )
    it = iter(loader)
    next(it)  # worker start-up and the first open of each video are not throughput
    t0 = time.perf_counter()
    n = 0
    for b in it:
        n += b["clip"].shape[0]
    return n / max(time.perf_counter() - t0, 1e-9)


def reopen_rate(dataset: Dataset, history: int, future: int, clips: int) -> float:
    """Baseline: open the log's video again for every clip (Dataset.read_video)."""
    windows, _ = find_windows(dataset, history, future)
    order = np.random.default_rng(0).permutation(windows.height)[:clips]
    rows = [windows.row(int(i), named=True) for i in order]
    t0 = time.perf_counter()
    for w in rows:
        dataset.read_video(w["log_id"], list(range(w["anchor_frame"] - history + 1, w["anchor_frame"] + 1)))
    return len(rows) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pipeline", type=Path, default=Path("pipelines/demo.toml"))
    ap.add_argument("--logs", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--steps", type=int, default=6, help="timed stage-4 steps per mode and repeat")
    ap.add_argument("--repeats", type=int, default=2, help="alternating repeats of the two stage-4 modes")
    ap.add_argument("--clips", type=int, default=192, help="clips read per loader setting")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_pipeline(args.pipeline)
    d = cfg.data
    print(
        f"pipeline {cfg.name}: {d.width}x{d.height}, history {d.history}, future {d.future}; torch threads "
        f"{torch.get_num_threads()}, device cpu, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        get_writer("nuscenes")(tmp / "src", logs=args.logs, seconds=args.seconds, seed=0)
        convert("nuscenes", tmp / "src", tmp / "ds", options=ConvertOptions(width=d.width, height=d.height))
        ds = Dataset(tmp / "ds")
        build_index(ds, d.history, d.future, 1)
        windows = ds.windows(d.history, d.future, 1).height
        print(f"corpus: {args.logs} logs x {args.seconds:g} s, {windows} windows")

        # checkpoints to start stage 4 from (a few steps each: speed does not depend on convergence)
        common = {"workers": 0, "split": "all", "max_steps": 2}
        run_stage(1, args.pipeline, data=tmp / "ds", out=tmp / "s1", **common)
        build_cache(tmp / "ds", tmp / "s1", "encoder", tmp / "c_enc", progress=False)
        run_stage(2, args.pipeline, cache=tmp / "c_enc", out=tmp / "s2", **common)
        t0 = time.perf_counter()
        build_cache(tmp / "ds", tmp / "s2", "resampler", tmp / "c_res", progress=False)
        cache_s = time.perf_counter() - t0
        run_stage(3, args.pipeline, cache=tmp / "c_res", out=tmp / "s3", **common)
        rate = windows / cache_s
        print(f"resampler cache of {windows} windows written in {cache_s:.1f} s ({rate:.1f} windows/s)")

        batch = cfg.stage4.batch_size
        modes = {
            "from the latent cache": {"cache": tmp / "c_res", "workers": 0},
            "encoder + resampler online": {"data": tmp / "ds", "workers": 2},
        }
        rates: dict[str, list[tuple[float, float]]] = {name: [] for name in modes}
        for repeat in range(args.repeats):  # alternate the modes so that a busy moment hits both
            for k, (name, kw) in enumerate(modes.items()):
                out = tmp / f"s4-{k}-{repeat}"
                run_stage(
                    4, args.pipeline, init=tmp / "s3", out=out, split="all", max_steps=args.steps + 1, **kw
                )
                rates[name].append(steady_rate(out, batch))
        print(f"stage 4, batch {batch} (best of {args.repeats}):")
        best = {name: max(r) for name, r in rates.items()}
        for name, (steps_s, samples_s) in best.items():
            print(f"  {name:<28} {steps_s:7.2f} steps/s  {samples_s:8.1f} samples/s")
        cached, online = (best[name][0] for name in modes)
        print(f"  {'speed-up of the cache':<28} {cached / online:7.1f}x")

        print(f"stage 1 video loader ({d.history}-frame clips of {d.width}x{d.height}, shuffled, batch 16):")
        print(
            f"  reopen the video per clip    {reopen_rate(ds, d.history, d.future, args.clips):7.1f} clips/s"
        )
        for workers in (0, 1, 2):
            rate = loader_rate(ds, d.history, d.future, workers, 16, args.clips)
            print(f"  WindowDataset, {workers} worker(s)     {rate:7.1f} clips/s")


if __name__ == "__main__":
    main()
