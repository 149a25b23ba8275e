"""`dawn-data convert`: any registered source -> the unified dataset.

Per log: read the source's LogRecord, pick the 2 Hz frames, resize each image to the dataset
size while encoding the video, and write the frames / log / map parts. Only one log's records
(with lazily loaded pixels) are held at a time per process.

With N workers, N processes convert: this one and a pool of N - 1 workers (forked on Linux), each
taking whole logs. A source whose index is large and whose per-log reading is cheap (nuScenes: the
devkit's tables) sets `read_in_parent`: only this process loads the index and reads the logs'
records, and the workers receive the records (pixels still lazy) and decode, encode and write;
at most QUEUED_PER_WORKER records per worker wait, so memory is one index plus a few logs,
however large the corpus and however many the workers. Other sources' workers read their logs
themselves.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import re
import sys
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dawn_data import __version__
from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.forking import fork_guard, park_inherited_video_state
from dawn_data.geometry import wrap_angle
from dawn_data.image import cover_frame, resized_intrinsics
from dawn_data.records import FrameRecord, LogRecord
from dawn_data.resample import Resampled, resample_indices
from dawn_data.schema import arrow_schema
from dawn_data.sources import SOURCES, import_source
from dawn_data.video import VideoWriter, set_decode_threads
from dawn_data.writer import (
    DatasetWriter,
    LogParts,
    source_fingerprint,
    staging_dir,
    write_json_atomic,
    write_table_atomic,
)

_LOG_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class ConvertOptions:
    fps: float = 2.0
    width: int = 512
    height: int = 256
    split: str = "auto"  # or train | val | test: overrides the source's split
    tolerance: float = 0.2  # fraction of the frame period a source frame may be off its slot
    source_options: dict[str, Any] = field(default_factory=dict)


@dataclass
class ConvertSummary:
    out: Path
    logs: int = 0
    frames: int = 0
    skipped: dict[str, str] = field(default_factory=dict)  # log -> reason
    resumed: int = 0
    gaps: int = 0


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if not m:
        raise ValueError(f"size must be WIDTHxHEIGHT, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = re.fullmatch(r"(\d+)/(\d+)", text.strip())
    if not m or int(m.group(2)) < 1 or int(m.group(1)) >= int(m.group(2)):
        raise ValueError(f"shard must be I/N with 0 <= I < N, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def select_shard(logs: list[str], shard: tuple[int, int] | None) -> list[str]:
    """Deterministic partition of the sorted log list: log k goes to shard k mod N."""
    if shard is None:
        return logs
    i, n = shard
    return [log for k, log in enumerate(sorted(logs)) if k % n == i]


def frame_rows(log_id: str, frames: list[FrameRecord], split: str) -> pa.Table:
    """The frames-table rows of one log's selected frames (schemas/frames.json); `split` is the log's."""

    def agents(f: FrameRecord):
        if f.agents is None:
            return None
        return [
            {
                "track_id": a.track_id,
                "category": a.category,
                "x": a.x,
                "y": a.y,
                "z": a.z,
                "length": a.length,
                "width": a.width,
                "height": a.height,
                "yaw": a.yaw,
                "vx": a.vx,
                "vy": a.vy,
            }
            for a in f.agents
        ]

    columns = {
        "log_id": [log_id] * len(frames),
        "split": [split] * len(frames),
        "frame_index": list(range(len(frames))),
        "timestamp_us": [f.timestamp_us for f in frames],
        "ego_x": [f.ego_x for f in frames],
        "ego_y": [f.ego_y for f in frames],
        "ego_z": [f.ego_z for f in frames],
        "ego_yaw": [wrap_angle(f.ego_yaw) for f in frames],
        "ego_vx": [f.ego_vx for f in frames],
        "ego_vy": [f.ego_vy for f in frames],
        "ego_ax": [f.ego_ax for f in frames],
        "ego_ay": [f.ego_ay for f in frames],
        "ego_yaw_rate": [f.ego_yaw_rate for f in frames],
        "driving_command": [f.driving_command for f in frames],
        "agents": [agents(f) for f in frames],
        "caption": [f.caption for f in frames],
        "traffic_lights": [
            None
            if f.traffic_lights is None
            else [
                {"id": x.id, "red": x.red, "stop_x": x.stop_x, "stop_y": x.stop_y, "phase": x.phase}
                for x in f.traffic_lights
            ]
            for f in frames
        ],
        "scenario": [f.scenario for f in frames],
        "source_token": [f.source_token for f in frames],
    }
    return pa.table(columns, schema=arrow_schema("frames"))


def select_frames(record: LogRecord, options: ConvertOptions) -> tuple[list[FrameRecord], Resampled]:
    """The log's frames in time order, resampled to the dataset rate (what becomes its rows)."""
    log_id = record.log_id
    if not _LOG_ID.match(log_id):
        raise DawnDataError(record.source_path, f"log id {log_id!r} is not a safe file name")
    frames = list(record.frames)
    if not frames:
        raise SkipLog(log_id, "log has no frames")
    t_us = np.array([f.timestamp_us for f in frames], dtype=np.int64)
    order = np.argsort(t_us, kind="stable")
    if np.any(np.diff(t_us[order]) == 0):
        dup = int(t_us[order][np.flatnonzero(np.diff(t_us[order]) == 0)[0]])
        raise DawnDataError(record.source_path, f"duplicate frame timestamp {dup} in log {log_id}")
    frames = [frames[i] for i in order]
    picked = resample_indices(t_us[order], options.fps, options.tolerance)
    return [frames[i] for i in picked.indices], picked


def convert_log(
    record: LogRecord, parts: LogParts, options: ConvertOptions, source_log: str
) -> dict[str, Any]:
    """Write one log's parts into the staging folder; returns its summary.

    `source_log` is the log's name in its source (what `Source.list_logs` returned).
    """
    log_id = record.log_id
    frames, picked = select_frames(record, options)

    cam = record.camera
    W, H = options.width, options.height
    video_path = parts.video(cam.name)
    with VideoWriter(video_path, options.fps, W, H) as video:
        for f in frames:
            image = cover_frame(f.image, W, H)
            if image.shape != (H, W, 3):
                raise DawnDataError(f.image_path, f"expected an RGB image, got shape {image.shape}")
            video.write(image)

    K = resized_intrinsics(cam.intrinsics, cam.width, cam.height, W, H)
    split = record.split if options.split == "auto" else options.split
    if split not in SPLITS:
        raise DawnDataError(record.source_path, f"split {split!r} is not one of {SPLITS}")
    has_map = any(layer.wkb for layer in record.maps)
    if has_map:
        layers = [(layer.layer, i, g) for layer in record.maps for i, g in enumerate(layer.wkb)]
        map_table = pa.table(
            {
                "layer": [x[0] for x in layers],
                "element_index": [x[1] for x in layers],
                "geometry": [x[2] for x in layers],
            },
            schema=arrow_schema("maps"),
        )
        write_table_atomic(
            map_table.sort_by([("layer", "ascending"), ("element_index", "ascending")]), parts.map
        )

    write_table_atomic(frame_rows(log_id, frames, split), parts.frames)
    log_row = {
        "log_id": [log_id],
        "source": [record.source],
        "source_log": [source_log],
        "split": [split],
        "num_frames": [len(frames)],
        "start_timestamp_us": [frames[0].timestamp_us],
        "duration_s": [(frames[-1].timestamp_us - frames[0].timestamp_us) / 1e6],
        "map_location": [record.map_location],
        "has_map": [has_map],
        "vehicle": [record.vehicle],
        "date": [record.date],
        "description": [record.description],
        "camera": [cam.name],
        "camera_intrinsics": [K.reshape(-1).tolist()],
        "camera_sensor2ego": [np.asarray(cam.sensor2ego, dtype=np.float64).reshape(-1).tolist()],
        "resample_gaps": [len(picked.gaps)],
    }
    write_table_atomic(pa.table(log_row, schema=arrow_schema("logs")), parts.log_row)
    summary = {
        "log_id": log_id,
        "source_log": source_log,
        "frames": len(frames),
        "gaps": picked.gaps,
        "camera": {
            "name": cam.name,
            "width": W,
            "height": H,
            "intrinsics": K.tolist(),
            "sensor2ego": np.asarray(cam.sensor2ego).tolist(),
        },
    }
    write_json_atomic(summary, parts.done)
    return summary


# One source instance per worker process: devkits with large indexes load once, not per log.
_WORKER_SOURCE: dict[tuple, Any] = {}


def _source_instance(spec: str, src: str, options: dict[str, Any]):
    """The Source at "module:attr" for `src`, created once per process."""
    key = (spec, src, tuple(sorted((k, repr(v)) for k, v in options.items())))
    if key not in _WORKER_SOURCE:
        _WORKER_SOURCE[key] = import_source(spec)(Path(src), **options)
    return _WORKER_SOURCE[key]


def _convert_one(
    spec: str, src: str, log: str, staging: str, options: ConvertOptions, record: LogRecord | None = None
) -> dict[str, Any]:
    """Convert one log: `record` when the parent read it (read_in_parent), else read here."""
    try:
        if record is None:
            record = _source_instance(spec, src, options.source_options).read_log(log)
        parts = LogParts(Path(staging), record.log_id)
        return {"status": "ok", "log": log, **convert_log(record, parts, options, log)}
    except SkipLog as e:
        return {"status": "skipped", "log": log, "reason": e.reason}


QUEUED_PER_WORKER = 2  # tasks submitted ahead per pool worker, so that none waits for this process


def _pool_context():
    """Forked workers on Linux, spawned elsewhere.

    A forked worker starts in milliseconds, with this process's imports and loaded index shared
    copy-on-write, where a spawned one spends about 0.3 s importing before its first log: on six
    logs of 40 frames that start was most of the gap to two workers' 2x. The workers fork when the
    pool is made, before this conversion decodes or encodes anything, under
    `dawn_data.forking.fork_guard`, and each first sets aside the video scaler it inherited, so that
    no decoder state of an earlier video job in this process reaches them. Not macOS, whose system
    frameworks are not fork-safe (Python spawns there by default), and not a fork server: its first
    worker blocks this process until the server has imported everything (~0.5 s).
    """
    return mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")


def _one_library_thread() -> tuple[int, int]:
    """Hold OpenCV, and the video decoders opened from now on, to one thread in this process; returns
    the previous (OpenCV, decoder) thread counts. Parallelism comes from the processes: library thread
    pools would only oversubscribe the cores."""
    import cv2

    previous = cv2.getNumThreads(), set_decode_threads(1)
    cv2.setNumThreads(1)
    return previous


def _worker_init() -> None:
    park_inherited_video_state()
    _one_library_thread()


def _start_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of `workers` processes; where they fork, they fork now, before this conversion has
    decoded anything in this process."""
    context = _pool_context()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_worker_init)
    if context.get_start_method() == "fork":
        with fork_guard():
            pool.submit(int)  # a fork context starts every worker at the first task
    return pool


def _run_parallel(
    workers: int,
    todo: list[str],
    task: Callable[[str], tuple | None],
    finished: Callable[[dict[str, Any]], None],
) -> None:
    """Convert `todo` with `workers` processes at once: this one and a pool of `workers - 1`.

    `task(log)` gives the arguments of `_convert_one` for a log (None for one it has already
    finished: skipped while read here). The pool is kept QUEUED_PER_WORKER tasks per worker
    ahead (a record read here is held until a worker takes it); otherwise, and for the last log,
    this process converts the log itself, which also keeps it busy while the pool's workers
    start. The first failure cancels what is queued and is raised.
    """
    import cv2

    limit = QUEUED_PER_WORKER * (workers - 1)
    threads, decode_threads = _one_library_thread()  # as in the workers; restored below
    pool = _start_pool(workers - 1)
    pending: set[Future] = set()
    try:
        for k, log in enumerate(todo):
            for fut in [f for f in pending if f.done()]:
                pending.remove(fut)
                finished(fut.result())
            args = task(log)
            if args is None:
                continue
            if len(pending) < limit and k < len(todo) - 1:
                pending.add(pool.submit(_convert_one, *args))
            else:
                finished(_convert_one(*args))
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                finished(fut.result())
    except BaseException:
        for fut in pending:
            fut.cancel()
        raise
    finally:
        pool.shutdown(wait=True)
        cv2.setNumThreads(threads)
        set_decode_threads(decode_threads)


def convert(
    source: str,
    src: Path,
    out: Path,
    *,
    options: ConvertOptions | None = None,
    workers: int = 1,
    shard: tuple[int, int] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> ConvertSummary:
    """Convert every log of `src` (or one shard of them) into the dataset at `out`."""
    options = options or ConvertOptions()
    src, out = Path(src), Path(out)
    if not src.exists():
        raise DawnDataError(src, "source folder does not exist")
    if resume and (out / "meta" / "info.json").exists() and not staging_dir(out).exists():
        # A finished dataset: nothing to resume.
        info = json.loads((out / "meta" / "info.json").read_text(encoding="utf-8"))
        return ConvertSummary(
            out,
            info["num_logs"],
            info["num_frames"],
            dict(info.get("skipped_logs") or {}),
            resumed=info["num_logs"],
        )
    if source not in SOURCES:
        raise KeyError(f"unknown source {source!r}; known: {', '.join(sorted(SOURCES))}")
    spec = SOURCES[source]  # workers import the class by its path, whatever registry they see
    reader = _source_instance(spec, str(src), options.source_options)
    all_logs = reader.list_logs()
    in_parent = bool(getattr(reader, "read_in_parent", False))
    logs = select_shard(all_logs, shard)
    writer = DatasetWriter(out, resume=resume, overwrite=overwrite or resume)
    summary = ConvertSummary(out=out)
    results: dict[str, dict[str, Any]] = {}
    done_before = {s["source_log"]: s for s in map(writer.done_summary, writer.finished_logs())}
    todo = []
    for log in logs:
        if resume and log in done_before:
            results[log] = {"status": "ok", **done_before[log]}
            summary.resumed += 1
        else:
            todo.append(log)

    def finished(result: dict[str, Any]) -> None:
        results[result["log"]] = result
        if progress:
            progress(len(results), len(logs), result)

    staging = str(writer.staging)

    def submit_args(log: str) -> tuple | None:
        if not in_parent:
            return (spec, str(src), log, staging, options)
        # Read here, from the one loaded index; the record (pixels still lazy) goes to a worker.
        try:
            return (spec, str(src), log, staging, options, reader.read_log(log))
        except SkipLog as e:
            finished({"status": "skipped", "log": log, "reason": e.reason})
            return None

    try:
        if workers <= 1:
            for log in todo:
                finished(_convert_one(spec, str(src), log, staging, options))
        else:
            _run_parallel(workers, todo, submit_args, finished)
    except BaseException:
        if not resume:
            writer.abort()
        raise

    cameras: dict[str, Any] = {}
    for log in logs:
        r = results[log]
        if r["status"] == "skipped":
            summary.skipped[log] = r["reason"]
            continue
        summary.logs += 1
        summary.frames += r["frames"]
        summary.gaps += len(r["gaps"])
        cameras.setdefault(r["camera"]["name"], r["camera"])
    # The fingerprint names the whole corpus and the options, not the shard, so that the shards of
    # one run share it and `dawn-data merge` can check that they belong together.
    fingerprint = source_fingerprint(
        {
            "source": source,
            "logs": all_logs,
            "fps": options.fps,
            "size": [options.width, options.height],
            "split": options.split,
            "converter_version": __version__,
            "source_options": options.source_options,
        }
    )
    writer.publish(
        {
            "sources": [source],
            "source_fingerprint": fingerprint,
            "fps": options.fps,
            "image_width": options.width,
            "image_height": options.height,
            "cameras": sorted(cameras),
            "camera_calibration": cameras,
            "video_codec": "h264",
            "skipped_logs": summary.skipped,
            "shard": None if shard is None else f"{shard[0]}/{shard[1]}",
        }
    )
    return summary
