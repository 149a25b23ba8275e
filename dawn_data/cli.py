"""`dawn-data` command line: synth, convert, index, validate, info, preview, export."""

from __future__ import annotations

import inspect
import json
import multiprocessing
from pathlib import Path
from typing import Optional

import typer

from dawn_data.cli_support import (
    add_version_option,
    bad_input_exits_1,
    bar_progress,
    choices,
    progress_bar,
)
from dawn_data.sources import SOURCES
from dawn_data.synth import WRITERS

app = typer.Typer(
    help="Unified driving dataset tools: synthetic corpora, conversion, window index, validation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
add_version_option(app, "dawn-data")

SynthFormat = choices("SynthFormat", sorted(WRITERS))
SourceName = choices("SourceName", sorted(SOURCES))
ConvertSplit = choices("ConvertSplit", ["auto", "train", "val", "test"])
ExportTasks = choices("ExportTasks", ["auto", "command"])  # = export.lerobot.TASK_SOURCES (imported lazily)


@app.command()
@bad_input_exits_1
def synth(
    source: SynthFormat = typer.Argument(..., help="Format to write (a source's real on-disk format)."),
    out: Path = typer.Option(..., "--out", help="Folder to create (must not exist)."),
    logs: int = typer.Option(4, "--logs", min=1, help="Number of logs (scenes) to generate."),
    seconds: float = typer.Option(20.0, "--seconds", min=1.0, help="Duration of each log in seconds."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same files."),
    scenarios: str = typer.Option(
        "",
        "--scenarios",
        help="Scenario families of the world, comma-separated: light, pedestrian, stopped, cutin (or all); "
        "none by default.",
    ),
    writer_option: list[str] = typer.Option(
        [], "--option", "-O", help="Extra KEY=VALUE option of the format's writer, e.g. mcap: flavour=ros2."
    ),
    workers: int = typer.Option(
        1,
        "--workers",
        min=1,
        help="Processes rendering logs at once (the files are byte-identical whatever the number).",
    ),
) -> None:
    """Write a small synthetic corpus of the procedural world in SOURCE's real on-disk format."""
    from dawn_data.synth import get_writer

    source = source.value
    if out.exists():
        raise FileExistsError(f"{out} exists; choose a new folder")
    writer = get_writer(source)
    extra = _key_values(writer_option, "--option")
    own = {"out", "logs", "seconds", "seed", "workers", "progress"}  # set by the command's own options
    accepted = set(inspect.signature(writer).parameters) - own
    unknown = sorted(set(extra) - accepted)
    if unknown:
        raise typer.BadParameter(f"{source} writer has no option {unknown}; it accepts {sorted(accepted)}")
    if scenarios:
        from dawn_data.synth.scenarios import parse_scenarios

        parse_scenarios(scenarios)  # a misspelt family fails here, before anything is written
        extra["scenarios"] = scenarios
    with progress_bar(f"synth {source}", "log", total=logs) as bar:
        progress = bar_progress(bar)
        writer(out, logs=logs, seconds=seconds, seed=seed, workers=workers, progress=progress, **extra)
    typer.echo(f"wrote {logs} synthetic {source} logs of {seconds:g} s to {out}")


@app.command()
@bad_input_exits_1
def convert(
    source: SourceName = typer.Argument(..., help="Source corpus format."),
    src: Path = typer.Option(..., "--src", help="Root folder of the source corpus."),
    out: Path = typer.Option(..., "--out", help="Unified dataset folder to write."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes converting logs in parallel."),
    shard: Optional[str] = typer.Option(None, "--shard", help="Convert only shard I/N of the sorted logs."),
    fps: float = typer.Option(2.0, "--fps", help="Frame rate of the unified dataset."),
    size: str = typer.Option(
        "512x256", "--size", help="Video frame size WIDTHxHEIGHT (resize to cover + crop)."
    ),
    split: ConvertSplit = typer.Option(
        "auto", "--split", help="Split of every log, or auto (the source's own split)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
    resume: bool = typer.Option(False, "--resume", help="Keep finished logs of an interrupted run."),
    version: Optional[str] = typer.Option(None, "--version", help="nuscenes: table version (auto-detected)."),
    image_topic: Optional[str] = typer.Option(
        None, "--image-topic", help="mcap: camera topic (default: the first CompressedImage topic)."
    ),
    pose_topic: Optional[str] = typer.Option(
        None, "--pose-topic", help="mcap: ego pose topic (default: the first PoseInFrame/Odometry topic)."
    ),
    source_option: list[str] = typer.Option(
        [], "--source-option", "-O", help="Extra KEY=VALUE option for the source reader (repeatable)."
    ),
) -> None:
    """Convert a source corpus into the unified Parquet + MP4 dataset."""
    from dawn_data.convert import ConvertOptions, parse_shard, parse_size
    from dawn_data.convert import convert as run_convert

    source, split = source.value, split.value
    if overwrite and resume:
        raise typer.BadParameter("--overwrite and --resume exclude each other")
    width, height = parse_size(size)
    source_options = _source_options(
        source, source_option, version=version, image_topic=image_topic, pose_topic=pose_topic
    )
    options = ConvertOptions(fps=fps, width=width, height=height, split=split, source_options=source_options)
    bar = progress_bar(f"convert {source}", "log")
    frames = 0

    def progress(done: int, total: int, result: dict) -> None:
        nonlocal frames
        bar.total = total
        frames += result.get("frames", 0)
        bar.set_postfix(frames=frames)
        bar.update(done - bar.n)

    try:
        summary = run_convert(
            source,
            src,
            out,
            options=options,
            workers=workers,
            shard=parse_shard(shard),
            overwrite=overwrite,
            resume=resume,
            progress=progress,
        )
    finally:
        bar.close()
    typer.echo(
        f"wrote {summary.logs} logs, {summary.frames} frames to {summary.out}"
        + (f" ({summary.resumed} resumed)" if summary.resumed else "")
        + (f"; {summary.gaps} resampling gaps" if summary.gaps else "")
    )
    if summary.skipped:
        typer.echo(f"skipped {len(summary.skipped)} logs:")
        for log, reason in summary.skipped.items():
            typer.echo(f"  {log}: {reason}")


SOURCE_FLAGS = {"version": "nuscenes", "image_topic": "mcap", "pose_topic": "mcap"}


def _source_options(source: str, pairs: list[str], **flags: str | None) -> dict[str, str]:
    """Source-specific flags and -O KEY=VALUE pairs -> keyword options of the Source class."""
    options: dict[str, str] = {}
    for name, value in flags.items():
        if value is None:
            continue
        if SOURCE_FLAGS[name] != source:
            raise typer.BadParameter(f"--{name.replace('_', '-')} applies to {SOURCE_FLAGS[name]} only")
        options[name] = value
    options.update(_key_values(pairs, "--source-option"))
    return options


def _key_values(pairs: list[str], flag: str) -> dict[str, str]:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"{flag} expects KEY=VALUE, got {pair!r}")
        out[key.replace("-", "_")] = value
    return out


@app.command()
@bad_input_exits_1
def index(
    dataset: Path = typer.Argument(..., help="Unified dataset folder."),
    history: int = typer.Option(
        4, "--history", min=1, help="History frames per window (the last is the anchor)."
    ),
    future: int = typer.Option(12, "--future", min=0, help="Future frames per window."),
    stride: int = typer.Option(
        1, "--stride", min=1, help="Frames between consecutive anchors (window_stride)."
    ),
) -> None:
    """Build the sliding-window index index/windows-hH-fF-sS.parquet."""
    import pyarrow.parquet as pq

    from dawn_data.dataset import Dataset
    from dawn_data.windows import build_index

    with progress_bar("index", "log") as bar:
        path = build_index(Dataset(dataset), history, future, stride, progress=bar_progress(bar))

    typer.echo(f"wrote {pq.read_metadata(path).num_rows} windows to {path}")


@app.command()
@bad_input_exits_1
def merge(
    inputs: list[Path] = typer.Argument(
        ..., help="Datasets to merge (e.g. every --shard I/N output of one run)."
    ),
    out: Path = typer.Option(..., "--out", help="Merged dataset folder to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
) -> None:
    """Merge shard outputs (or datasets with disjoint logs) into one dataset."""
    from dawn_data.merge import merge as run_merge

    with progress_bar("merge", "log") as bar:
        run_merge(inputs, out, overwrite=overwrite, progress=bar_progress(bar))
    typer.echo(f"merged {len(inputs)} datasets into {out}")


@app.command()
def validate(dataset: Path = typer.Argument(..., help="Unified dataset folder.")) -> None:
    """Check schema, frame counts, videos, index and maps; exit 0 only if all agree."""
    from dawn_data.validate import validate as run_validate

    with progress_bar("validate", "log") as bar:
        problems = run_validate(dataset, progress=bar_progress(bar))
    for p in problems:
        typer.echo(f"problem: {p}", err=True)
    if problems:
        typer.echo(f"{dataset}: {len(problems)} problems", err=True)
        raise typer.Exit(1)
    typer.echo(f"{dataset}: valid")


@app.command()
@bad_input_exits_1
def info(
    dataset: Path = typer.Argument(..., help="Unified dataset folder."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
) -> None:
    """Counts, durations, sources, splits and disk use of a dataset."""
    from dawn_data.info import describe, summary

    typer.echo(json.dumps(summary(dataset), indent=2) if as_json else describe(dataset))


@app.command()
@bad_input_exits_1
def preview(
    dataset: Path = typer.Argument(..., help="Unified dataset folder."),
    log: str = typer.Option(..., "--log", help="Log id to preview."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Output FILE.png (contact sheet) or FILE.mp4 (every frame)."
    ),
    rrd: Optional[Path] = typer.Option(
        None,
        "--rrd",
        help="Also (or instead) write FILE.rrd, a Rerun recording of the log over time: camera video, "
        "ego path, agent boxes, map polygons (needs rerun-sdk).",
    ),
    frames: int = typer.Option(8, "--frames", min=1, help="Frames on the contact sheet."),
    future: int = typer.Option(8, "--future", min=1, help="Future poses drawn (0.5 s apart at 2 Hz)."),
) -> None:
    """Front view with the future trajectory drawn on it, plus a BEV inset; or a Rerun recording."""
    from dawn_data.preview import write_preview, write_rrd

    if out is None and rrd is None:
        raise typer.BadParameter("give --out FILE.png|FILE.mp4, --rrd FILE.rrd, or both")
    if out is not None:
        write_preview(dataset, log, out, frames=frames, future=future)
        typer.echo(f"wrote {out}")
    if rrd is not None:
        write_rrd(dataset, log, rrd, future=future)
        typer.echo(f"wrote {rrd}")


export_app = typer.Typer(
    help="Write a unified dataset in another tool's format.", no_args_is_help=True, add_completion=False
)
app.add_typer(export_app, name="export")


@export_app.command("lerobot")
@bad_input_exits_1
def export_lerobot(
    dataset: Path = typer.Argument(..., help="Unified dataset folder."),
    out: Path = typer.Option(..., "--out", help="Folder of the LeRobot dataset to write (must not exist)."),
    tasks: ExportTasks = typer.Option(
        "auto", "--tasks", help="auto: a frame's caption where it has one, else its driving command; command."
    ),
    data_file_mb: int = typer.Option(
        100, "--data-file-mb", min=1, help="Start a new data file past this size."
    ),
    video_file_mb: int = typer.Option(
        200, "--video-file-mb", min=1, help="Start a new video file past this size."
    ),
    chunks_size: int = typer.Option(1000, "--chunks-size", min=1, help="Files per chunk-NNN folder."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing folder at --out."),
) -> None:
    """LeRobot dataset v3.0: one episode per log, videos joined without re-encoding."""
    from dawn_data.export.lerobot import ExportOptions
    from dawn_data.export.lerobot import export_lerobot as run_export

    bars: dict = {}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = progress_bar(f"export {stage}", "log", total)
        bar.update(done - bar.n)

    options = ExportOptions(
        tasks=tasks.value, chunks_size=chunks_size, data_file_mb=data_file_mb, video_file_mb=video_file_mb
    )
    try:
        summary = run_export(dataset, out, options, overwrite=overwrite, progress=progress)
    finally:
        for bar in bars.values():
            bar.close()
    typer.echo(
        f"wrote {summary.episodes} episodes, {summary.frames} frames, {summary.tasks} tasks "
        f"({summary.data_files} data files, {summary.video_files} video files) to {summary.out}"
    )


def _register_cache() -> None:
    # Provided by the model package (entry point); torch and the model load inside the command.
    if multiprocessing.current_process().name != "MainProcess":
        # A spawned worker (convert, synth) re-imports this module as its parent's main and never runs
        # a command; the entry point would import the latent cache and polars into every worker's start.
        return
    from dawn_data.cache_cli import cache_latents

    app.command("cache-latents")(cache_latents)


_register_cache()


def main() -> None:
    app()
