"""`dawn-model train` and `dawn-model plot-run`, as plain typer functions.

The model command line registers them with one line each (``app.command("train")(train)``);
``python -m dawn_model.train`` runs them on their own, which is also how ``torchrun`` starts a
multi-process run.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer

from dawn_data.errors import DawnDataError

if TYPE_CHECKING:
    from dawn_model.config import PipelineConfig


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(1)


def build_task(
    stage: int,
    pipeline,
    data: Path | None,
    cache: Path | None,
    init: Path | None,
    workers: int,
    split: str,
    stride: int | None = None,
    init_encoder: str | None = None,
):
    """The Task of a stage (found in the stage registry) from the command's inputs."""
    from dawn_model.train.stages import stage as find_stage

    if init_encoder is not None and stage != 1:
        raise DawnDataError(
            None,
            "--init-encoder starts stage 1; to skip stage 1, build the encoder cache with "
            "`dawn-data cache-latents --init-encoder ...` and train stage 2 on it",
        )
    if stage != 1 and cache is not None and stride is not None:
        raise DawnDataError(
            cache, "a cache holds the windows it was built on; --stride applies to --data only"
        )
    extra = {"init_encoder": init_encoder} if stage == 1 else {}
    return find_stage(stage).task_class()(
        pipeline,
        data=data,
        cache=cache,
        init=init,
        split=split,
        num_workers=workers,
        stride=stride,
        **extra,
    )


def train(
    stage: int = typer.Option(..., "--stage", min=1, max=4, help="Training stage 1, 2, 3 or 4."),
    pipeline: Path = typer.Option(..., "--pipeline", help="Pipeline TOML (model sizes, stage schedules)."),
    data: Optional[Path] = typer.Option(
        None, "--data", help="Unified dataset (stage 1; targets of stages 2-4)."
    ),
    cache: Optional[Path] = typer.Option(
        None, "--cache", help="Latent cache (stage 2: encoder level; 3-4: resampler)."
    ),
    out: Optional[Path] = typer.Option(None, "--out", help="Run folder (default runs/PIPELINE-stageN)."),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the run in --out from its last checkpoint; refused when the configuration or the "
        "inputs (dataset, cache, parent checkpoint) differ from the interrupted run's.",
    ),
    init: Optional[Path] = typer.Option(
        None,
        "--init",
        help="Checkpoint or run to start from (stage 4: the stage-3 run; default: the cache's).",
    ),
    init_encoder: Optional[str] = typer.Option(
        None,
        "--init-encoder",
        help="Stage 1: start student and EMA teacher from V-JEPA 2 weights: a Hugging Face VJEPA2Model "
        "folder, an official .pt (encoder / target_encoder) or a Hub id (fetched when online).",
    ),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, help="Stop after this many steps."),
    checkpoint_every: Optional[int] = typer.Option(
        None, "--checkpoint-every", min=1, help="Steps between checkpoints (default: one per epoch)."
    ),
    keep: int = typer.Option(2, "--keep-checkpoints", min=1, help="Periodic checkpoints to keep."),
    workers: int = typer.Option(2, "--workers", min=0, help="DataLoader worker processes."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda or cuda:N (default: GPU if any)."),
    split: str = typer.Option("train", "--split", help="Windows to train on: train, val, test or all."),
    stride: Optional[int] = typer.Option(
        None, "--stride", min=1, help="Window index stride with --data (default: the smallest indexed)."
    ),
) -> None:
    """Train one DAWN stage; under torchrun the same command trains with DDP."""
    try:
        result = run_stage(
            stage,
            pipeline,
            data,
            cache,
            out,
            resume,
            init,
            max_steps,
            checkpoint_every,
            keep,
            workers,
            device,
            split,
            stride,
            init_encoder,
        )
    except DawnDataError as e:
        _fail(str(e))
    if result is not None:
        typer.echo(result)


def run_stage(
    stage: int,
    pipeline: Path | PipelineConfig,
    data: Path | None = None,
    cache: Path | None = None,
    out: Path | None = None,
    resume: bool = False,
    init: Path | None = None,
    max_steps: int | None = None,
    checkpoint_every: int | None = None,
    keep: int = 2,
    workers: int = 2,
    device: str | None = None,
    split: str = "train",
    stride: int | None = None,
    init_encoder: str | None = None,
) -> str | None:
    """Train a stage; returns the summary line on the main rank. ``pipeline``: a TOML path or a
    ``PipelineConfig`` (the trained ablations build one per variant)."""
    from dawn_model.config import PipelineConfig, load_pipeline
    from dawn_model.train.distributed import barrier, init_distributed, shutdown
    from dawn_model.train.loop import LoopOptions, run_training

    if isinstance(pipeline, PipelineConfig):
        cfg, source = pipeline, {"pipeline_name": pipeline.name}
    else:
        cfg, source = load_pipeline(pipeline), {"pipeline_file": str(Path(pipeline).resolve())}
    out = out or Path("runs") / f"{cfg.name}-stage{stage}"
    env = init_distributed(device)
    try:
        task = build_task(stage, cfg, data, cache, init, workers, split, stride, init_encoder)
        opts = LoopOptions(
            run=out,
            resume=resume,
            max_steps=max_steps,
            checkpoint_every=checkpoint_every,
            keep_checkpoints=keep,
            extra_run_info=source,
        )
        result = run_training(task, cfg, cfg.stage(stage), env, opts)
        # ranks tear their process group down together: a gloo rank that destroys it while another
        # still finishes its run can abort ("terminate called without an active exception")
        barrier(env)
    finally:
        shutdown(env)
    if not env.is_main:
        return None
    loss = result.last_metrics.get("loss")
    where = f"final checkpoint {result.final}" if result.final else f"checkpoints in {out / 'checkpoints'}"
    return (
        f"stage {stage}: {result.steps_done}/{result.total_steps} steps"
        + (f", loss {loss:.4f}" if loss is not None else "")
        + (f", {result.samples_per_s:.1f} samples/s" if result.samples_per_s else "")
        + f"; {where}"
    )


def plot_run(
    run: Path = typer.Argument(..., help="Run folder (with metrics.jsonl)."),
    out: Optional[Path] = typer.Option(None, "--out", help="PNG to write (default RUN/losses.png)."),
    smoothing: int = typer.Option(0, "--smoothing", min=0, help="Moving-average window (0: automatic)."),
) -> None:
    """Draw the loss curves of a training run to a PNG."""
    from dawn_model.train.plot import plot_run as draw

    try:
        path = draw(run, out, smoothing)
    except DawnDataError as e:
        _fail(str(e))
    typer.echo(f"wrote {path}")
