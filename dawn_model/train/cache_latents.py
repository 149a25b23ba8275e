"""`dawn-data cache-latents`: encode every window of a dataset once and store the latents.

The command belongs to the model package and plugs into the ``dawn-data`` command line through the
``dawn_data.commands`` entry point (``dawn_data`` itself never imports the model). It also runs on its own
(``python -m dawn_model.train.cache_latents``), which is how ``torchrun`` starts it on several processes:
each rank writes the shards ``rank, rank + world, ...``, and rank 0 writes the index once all are there.
This module imports only typer at load time, so registering the command costs ``dawn-data`` nothing;
torch and the model load inside the command.

Latents come from a training checkpoint (``--checkpoint``), or, for the encoder level when stage 1 is
skipped, straight from pretrained V-JEPA 2 weights (``--init-encoder`` with ``--pipeline``): the cache then
holds, under ``CACHE/checkpoint``, the stage-0 checkpoint it was made with (the pipeline's model with the
pretrained encoder and EMA teacher), which stage 2 starts from.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from dawn_data.cli_support import choices
from dawn_data.errors import DawnDataError
from dawn_data.latent_cache import DTYPES, LEVELS

CacheLevel = choices("CacheLevel", list(LEVELS))
CacheDtype = choices("CacheDtype", list(DTYPES))
Precision = choices("Precision", ["bf16", "fp32"])


def cache_latents(
    dataset: Path = typer.Argument(..., help="Unified dataset folder (with its window index)."),
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", help="Training checkpoint or run folder to encode with."
    ),
    init_encoder: Optional[str] = typer.Option(
        None,
        "--init-encoder",
        help="Instead of --checkpoint (encoder level, stage 1 skipped): V-JEPA 2 weights, a Hugging Face "
        "VJEPA2Model folder, an official .pt or a Hub id; needs --pipeline.",
    ),
    pipeline: Optional[Path] = typer.Option(
        None, "--pipeline", help="Pipeline TOML of the model, with --init-encoder."
    ),
    level: CacheLevel = typer.Option(
        ..., "--level", help="encoder (dense tokens, stage 2) or resampler (z, z_target)."
    ),
    out: Path = typer.Option(..., "--out", help="Cache folder to write (resumed if it holds the same plan)."),
    dtype: CacheDtype = typer.Option("bf16", "--dtype", help="Storage dtype of the latents."),
    batch_size: int = typer.Option(16, "--batch-size", min=1, help="Clips per encoder forward pass."),
    shard_size: Optional[int] = typer.Option(
        None, "--shard-size", min=1, help="Windows per shard (default: about 256 MiB per shard)."
    ),
    stride: Optional[int] = typer.Option(
        None, "--stride", min=1, help="Window index stride (default: smallest)."
    ),
    device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda or cuda:N (default: GPU if any)."),
    precision: Precision = typer.Option(
        "bf16", "--precision", help="bf16 autocast where supported, or fp32."
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace a cache of different inputs at --out."
    ),
) -> None:
    """Cache encoder-level or resampler-level latents of every window for stages 2-4."""
    try:
        summary = build_cache(
            dataset,
            checkpoint,
            level.value,
            out,
            init_encoder=init_encoder,
            pipeline=pipeline,
            dtype=dtype.value,
            batch_size=batch_size,
            shard_size=shard_size,
            stride=stride,
            device=device,
            precision=precision.value,
            overwrite=overwrite,
        )
    except DawnDataError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    if summary is not None:
        typer.echo(summary)


def build_cache(
    dataset: str | Path,
    checkpoint: str | Path | None,
    level: str,
    out: str | Path,
    init_encoder: str | Path | None = None,
    pipeline: str | Path | None = None,
    dtype: str = "bf16",
    batch_size: int = 16,
    shard_size: int | None = None,
    stride: int | None = None,
    device: str | None = None,
    precision: str = "bf16",
    overwrite: bool = False,
    progress: bool = True,
) -> str | None:
    """Write (or finish) a latent cache; returns the summary line on rank 0, None elsewhere."""
    from tqdm import tqdm

    from dawn_data.dataset import Dataset, windows_filename
    from dawn_data.latent_cache import (
        DTYPES,
        LEVELS,
        CachePlan,
        dataset_fingerprint,
        finalize,
        open_for_writing,
        shard_path,
        shard_size_for,
        write_shard,
    )
    from dawn_data.reader_pool import ReaderPool
    from dawn_data.windows import find_windows

    if level not in LEVELS:
        raise DawnDataError(None, f"--level must be one of {', '.join(LEVELS)}, got {level!r}")
    if dtype not in DTYPES:
        raise DawnDataError(None, f"--dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    if precision not in ("bf16", "fp32"):
        raise DawnDataError(None, f"--precision must be bf16 or fp32, got {precision!r}")
    if (checkpoint is None) == (init_encoder is None):
        raise DawnDataError(None, "pass --checkpoint (a training run) or --init-encoder (V-JEPA 2 weights)")
    if init_encoder is not None and (level != "encoder" or pipeline is None):
        raise DawnDataError(
            init_encoder,
            "--init-encoder makes encoder-level caches (resampler latents need a trained stage-2 "
            "checkpoint) and needs --pipeline for the model configuration",
        )

    # torch and the model only from here on
    from dawn_model.config import to_dict
    from dawn_model.train.distributed import barrier, init_distributed, shutdown
    from dawn_model.train.latents import describe_checkpoint, load_latent_models, shard_latents

    out = Path(out)
    ds = Dataset(dataset)
    env = init_distributed(device)
    try:
        if init_encoder is not None:
            checkpoint = _pretrained_parent(pipeline, init_encoder, out, env, overwrite)
        models = load_latent_models(checkpoint, level, env.device, precision)
        history, future = models.cfg.encoder.frames, models.cfg.predictor.target_frames
        windows, used_stride = find_windows(ds, history, future, stride)
        name = windows_filename(history, future, used_stride)
        shapes = models.shapes(level, future)
        plan = CachePlan(
            level=level,
            dataset_path=str(ds.root.resolve()),
            dataset_fingerprint=dataset_fingerprint(ds, name),
            windows_name=name,
            windows=windows,
            shapes=shapes,
            dtype=dtype,
            shard_size=shard_size or shard_size_for(shapes, dtype),
            checkpoint=describe_checkpoint(models),
            model_config=to_dict(models.cfg),
        )
        # rank 0 settles the manifest before the others look at the folder
        pending = open_for_writing(out, plan, 0, env.world_size, overwrite) if env.is_main else []
        barrier(env)
        if not env.is_main:
            pending = open_for_writing(out, plan, env.rank, env.world_size, overwrite)
        if env.is_main:
            for stale in (out / "shards").glob("shard-*.safetensors"):  # left by an overwritten plan
                if int(stale.stem.split("-")[1]) >= plan.num_shards:
                    stale.unlink()
        mine = len(plan.shards_of_rank(env.rank, env.world_size))
        bar = tqdm(
            total=mine,
            initial=mine - len(pending),
            desc=f"cache {level} (rank {env.rank})",
            unit="shard",
            file=sys.stderr,
            disable=not progress,
            dynamic_ncols=True,
        )
        pool = ReaderPool()
        try:
            for shard in pending:
                arrays = shard_latents(
                    models, level, ds, plan.shard_windows(shard), history, future, pool, batch_size
                )
                write_shard(out, plan, shard, arrays)
                bar.update(1)
        finally:
            pool.close()
            bar.close()
        barrier(env)
        if not env.is_main:
            return None
        finalize(out, plan)
        size = sum(shard_path(out, s).stat().st_size for s in range(plan.num_shards))
        return (
            f"cached {level} latents of {windows.height} windows in {plan.num_shards} shards "
            f"({size / 2**20:.1f} MiB, {dtype}) to {out}"
            + (f"; {mine - len(pending)} shards were already done" if len(pending) < mine else "")
        )
    finally:
        shutdown(env)


def _pretrained_parent(pipeline: str | Path, source: str | Path, out: Path, env, overwrite: bool) -> Path:
    """The stage-0 checkpoint of a cache made from pretrained weights, at ``out/checkpoint``.

    Rank 0 writes it beside the cache first and moves it in only if the folder is free or holds a cache of
    the same weights, so that a cache of other inputs is refused without being touched."""
    import shutil

    from dawn_model.config import load_pipeline
    from dawn_model.train import checkpoint as ckpt
    from dawn_model.train.distributed import barrier
    from dawn_model.train.pretrained import pretrained_checkpoint

    final = out / "checkpoint"
    if env.is_main:
        tmp = out.with_name(f".{out.name}.checkpoint.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        pretrained_checkpoint(load_pipeline(pipeline), source, tmp)
        sha = ckpt.checkpoint_sha256(tmp)
        if (out / "manifest.json").exists():
            old = json.loads((out / "manifest.json").read_text(encoding="utf-8")).get("checkpoint", {})
            if old.get("sha256") != sha and not overwrite:
                shutil.rmtree(tmp)
                was = str(old.get("sha256"))[:12]
                raise DawnDataError(
                    out,
                    f"holds a latent cache of different inputs (checkpoint sha256 {was} vs {sha[:12]}); "
                    "choose a new --out or pass --overwrite",
                )
        elif out.exists() and any(out.iterdir()):
            shutil.rmtree(tmp)
            raise DawnDataError(out, "exists and is not a latent cache; choose a new --out")
        out.mkdir(parents=True, exist_ok=True)
        if final.exists():
            shutil.rmtree(final)
        tmp.replace(final)
    barrier(env)
    return final


if __name__ == "__main__":
    typer.run(cache_latents)
