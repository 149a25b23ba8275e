"""Training throughput: stage 4 from the latent cache vs. recomputing encoder + resampler online, and
the stage-1 video loader in clips/s.

Builds a small synthetic nuScenes corpus at the pipeline's image size, runs stages 1-3 for a few steps to
get checkpoints, caches resampler latents, then times stage 4 twice on the same windows: reading z and
z_target from the memory-mapped cache, and encoding every window's history + future clips with the frozen
student and EMA teacher at every step (what the cache saves). The video loader is timed through a
DataLoader with 0, 1 and 2 workers against reopening the video for every clip.

    python benchmarks/train.py [--pipeline pipelines/demo.toml] [--logs 2] [--seconds 20] [--steps 6]

At the paper's size stages 1-3 cannot run on a CPU even for a few steps: ``--untrained-parent`` starts
stage 4 from an untrained stage-3 checkpoint instead (the pipeline's model as built, its EMA teachers equal
to its encoder and resampler; step time does not depend on the weights), ``--batch`` sets the stage-4
batch and ``--no-loader`` skips the loader part:

    python benchmarks/train.py --pipeline pipelines/paper_navsim.toml --untrained-parent --batch 1 \
        --logs 1 --seconds 9 --steps 2 --repeats 1 --no-loader

On a shared machine pass --threads 1: small models lose far more to oversubscribed cores than they gain.
``--device cuda`` times stage 4 on the GPU (``benchmarks/gpu.sh``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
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
from dawn_model.config import PipelineConfig, load_pipeline, to_dict
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.cache_latents import build_cache
from dawn_model.train.cli import run_stage
from dawn_model.train.distributed import DistEnv, ShardedBatchSampler
from dawn_model.train.lineage import build_model, prefixed
from dawn_model.train.logging import read_metrics


def steady_rate(run: Path, batch: int) -> tuple[float, float]:
    """(steps/s, samples/s): median over the steps after the first (which includes start-up)."""
    times = [r["step_time_s"] for r in read_metrics(run)][1:]
    step = float(np.median(times))
    return 1.0 / step, batch / step


def untrained_parent(pipeline: PipelineConfig, out: Path) -> Path:
    """A stage-3 checkpoint of the pipeline's freshly built model, its EMA teachers equal to its encoder
    and resampler: the modules stage 4 inherits, with the shapes (not the weights) stages 1-3 would give."""
    model = build_model(pipeline, pipeline.stage1.seed)
    state = {
        "stage": 3,
        "step": 0,
        "epoch": 0,
        "total_steps": 0,
        "metrics": {},
        "rng": [],
        "lineage": {"untrained": "benchmarks/train.py"},
        "pipeline": to_dict(pipeline),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    teacher = {**prefixed("encoder", model.encoder), **prefixed("resampler", model.resampler)}
    return ckpt.write_checkpoint(out, model, state, teacher=teacher)


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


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
    ap.add_argument("--batch", type=int, default=0, help="stage-4 batch size (0: the pipeline's)")
    ap.add_argument(
        "--untrained-parent",
        action="store_true",
        help="start stage 4 from an untrained stage-3 checkpoint instead of running stages 1-3",
    )
    ap.add_argument("--no-loader", action="store_true", help="skip the stage-1 video loader timings")
    ap.add_argument("--device", default="cpu", help="device of the cache building and stage 4 (cpu, cuda)")
    ap.add_argument("--only-cache", action="store_true", help="time stage 4 from the cache only (not online)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_pipeline(args.pipeline)
    if args.batch:
        cfg = dataclasses.replace(cfg, stage4=dataclasses.replace(cfg.stage4, batch_size=args.batch))
    d = cfg.data
    device = args.device
    where = torch.cuda.get_device_name() if device.startswith("cuda") else f"cpu, {os.cpu_count()} cores"
    print(
        f"pipeline {cfg.name}: {d.width}x{d.height}, history {d.history}, future {d.future}; torch threads "
        f"{torch.get_num_threads()}, device {where}, load {os.getloadavg()[0]:.1f}"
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
        common = {"workers": 0, "split": "all", "max_steps": 2, "device": device}
        if args.untrained_parent:
            parent = s2 = untrained_parent(cfg, tmp / "s3")
        else:
            run_stage(1, cfg, data=tmp / "ds", out=tmp / "s1", **common)
            build_cache(tmp / "ds", tmp / "s1", "encoder", tmp / "c_enc", progress=False, device=device)
            run_stage(2, cfg, cache=tmp / "c_enc", out=tmp / "s2", **common)
            s2, parent = tmp / "s2", tmp / "s3"
        t0 = time.perf_counter()
        build_cache(tmp / "ds", s2, "resampler", tmp / "c_res", progress=False, device=device)
        cache_s = time.perf_counter() - t0
        if not args.untrained_parent:
            run_stage(3, cfg, cache=tmp / "c_res", out=parent, **common)
        rate = windows / cache_s
        print(f"resampler cache of {windows} windows written in {cache_s:.1f} s ({rate:.2f} windows/s)")

        batch = cfg.stage4.batch_size
        modes = {"from the latent cache": {"cache": tmp / "c_res", "workers": 0}}
        if not args.only_cache:
            modes["encoder + resampler online"] = {"data": tmp / "ds", "workers": 2}
        rates: dict[str, list[tuple[float, float]]] = {name: [] for name in modes}
        for repeat in range(args.repeats):  # alternate the modes so that a busy moment hits both
            for k, (name, kw) in enumerate(modes.items()):
                out = tmp / f"s4-{k}-{repeat}"
                run_stage(
                    4, cfg, init=parent, out=out, split="all", max_steps=args.steps + 1, device=device, **kw
                )
                rates[name].append(steady_rate(out, batch))
        print(f"stage 4, batch {batch} (best of {args.repeats}; peak memory {peak_rss_gib():.1f} GiB):")
        best = {name: max(r) for name, r in rates.items()}
        for name, (steps_s, samples_s) in best.items():
            print(f"  {name:<28} {steps_s:9.4f} steps/s  {samples_s:8.2f} samples/s")
        if len(best) == 2:
            cached, online = (best[name][0] for name in modes)
            print(f"  {'speed-up of the cache':<28} {cached / online:9.1f}x")
        if args.no_loader:
            return

        print(f"stage 1 video loader ({d.history}-frame clips of {d.width}x{d.height}, shuffled, batch 16):")
        print(
            f"  reopen the video per clip    {reopen_rate(ds, d.history, d.future, args.clips):7.1f} clips/s"
        )
        for workers in (0, 1, 2):
            rate = loader_rate(ds, d.history, d.future, workers, 16, args.clips)
            print(f"  WindowDataset, {workers} worker(s)     {rate:7.1f} clips/s")


if __name__ == "__main__":
    main()
