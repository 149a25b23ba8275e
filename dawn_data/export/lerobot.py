"""`dawn-data export lerobot`: a unified dataset as a LeRobot dataset (format v3.0).

One episode per log. Episodes are ordered by split (train, val, test), then by log id, so that
info.json's `splits` ranges name each split exactly; meta/episodes keeps each episode's `log_id`,
`split`, `resample_gaps` and pose origin (`ego_origin_x/y/z`) beside LeRobot's own columns. Frames
map one to one (frame k of a log is frame k of its episode), and the videos are the unified dataset's
own H.264 streams joined without re-encoding.

Features of a frame (what each one may know is the unified schema's rule):
- `observation.images.CAMERA`: the camera video.
- `observation.state` (float32: vx, vy, ax, ay, yaw_rate): ego status in the ego frame at the frame,
  as recorded or derived from the past; NaN where the source has no value (e.g. the first frame).
- `observation.ego_pose` (float32: x, y, z, yaw): global pose less the episode's first position, which
  meta/episodes keeps (`ego_origin_x/y/z`, float64): LeRobot hands every number to torch as float32,
  whose 0.5 m steps at map coordinates of a few thousand kilometres would blur the path.
- `observation.driving_command` (int8): 0 left, 1 straight, 2 right, 3 unknown (also where the
  source has none). Where a source records no command it was derived from the future path (the
  nuScenes convention), like the unified column it comes from.
- `observation.timestamp_us` (int64): the source timestamp; `timestamp` is the video position k / fps.
- `action` (float32: dx, dy, dyaw): the motion to the next frame in this frame's ego coordinates, the
  label a policy learns to output; it is derived from the next frame, and NaN on an episode's last frame.
- task: the frame's caption where it has one (CoVLA), else its driving command in words.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from dawn_data.card import write_card
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.export import lerobot_format as fmt
from dawn_data.export.mp4_concat import concat_mp4
from dawn_data.export.stats import combine, numeric_stats, sample_positions, to_json, video_stats
from dawn_data.staging import staged_folder
from dawn_data.targets import poses_in_frame
from dawn_data.video import VideoReader

SPLIT_ORDER = ("train", "val", "test")
COMMAND_TASKS = {0: "turn left", 1: "go straight", 2: "turn right", 3: "follow the lane"}
TASK_SOURCES = ("auto", "command")
STATE_COLUMNS = ["ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_yaw_rate"]
POSE_COLUMNS = ["ego_x", "ego_y", "ego_z", "ego_yaw"]
ROBOT_TYPE = "car"
PARQUET = {"compression": "snappy", "use_dictionary": True}


@dataclass
class ExportOptions:
    tasks: str = "auto"  # auto: caption where there is one, else the command; command: always the command
    chunks_size: int = fmt.CHUNKS_SIZE
    data_file_mb: int = fmt.DATA_FILE_MB
    video_file_mb: int = fmt.VIDEO_FILE_MB


@dataclass
class ExportSummary:
    out: Path
    episodes: int
    frames: int
    tasks: int
    data_files: int
    video_files: int


def features_for(camera: str, width: int, height: int) -> dict[str, dict[str, Any]]:
    """info.json `features`, in column order (the video first, LeRobot's default columns last)."""
    return {
        f"observation.images.{camera}": {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": [5],
            "names": ["vx", "vy", "ax", "ay", "yaw_rate"],
        },
        "observation.ego_pose": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "yaw"]},
        "observation.driving_command": {"dtype": "int8", "shape": [1], "names": None},
        "observation.timestamp_us": {"dtype": "int64", "shape": [1], "names": None},
        "action": {"dtype": "float32", "shape": [3], "names": ["dx", "dy", "dyaw"]},
        **{k: dict(v) for k, v in fmt.DEFAULT_FEATURES.items()},
    }


def frame_tasks(frames: pl.DataFrame, source: str) -> list[str]:
    """The task of every frame of a log."""
    commands = frames["driving_command"].fill_null(3).to_list()
    captions = frames["caption"].to_list() if source == "auto" else [None] * len(commands)
    return [
        caption.strip() if caption and caption.strip() else COMMAND_TASKS.get(int(cmd), COMMAND_TASKS[3])
        for caption, cmd in zip(captions, commands)
    ]


def next_step_actions(pose: np.ndarray) -> np.ndarray:
    """(N, 4) global x, y, z, yaw -> (N, 3) motion to the next frame in each frame's ego frame."""
    out = np.full((len(pose), 3), np.nan)
    if len(pose) > 1:
        out[:-1] = poses_in_frame(
            pose[1:, 0], pose[1:, 1], pose[1:, 3], pose[:-1, 0], pose[:-1, 1], pose[:-1, 3]
        )
    return out


def _column(values: np.ndarray, feature: dict[str, Any]) -> pa.Array:
    typ = fmt.arrow_type(feature)
    if pa.types.is_fixed_size_list(typ):
        flat = pa.array(np.ascontiguousarray(values, dtype=feature["dtype"]).reshape(-1), typ.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, typ.list_size)
    return pa.array(np.asarray(values, dtype=feature["dtype"]).reshape(-1), typ)


class _RollingFiles:
    """Assigns consecutive items to chunk/file positions, starting a new file past a size limit."""

    def __init__(self, limit_mb: float, chunks_size: int) -> None:
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size = chunks_size
        self.position = -1
        self.size = 0.0

    def place(self, nbytes: float) -> tuple[int, int, bool]:
        """(chunk_index, file_index, starts_a_new_file) for an item of `nbytes`."""
        new = self.position < 0 or (self.size > 0 and self.size + nbytes > self.limit)
        if new:
            self.position += 1
            self.size = 0.0
        self.size += nbytes
        return (*fmt.chunk_file(self.position, self.chunks_size), new)


class _ParquetFiles:
    """Writes tables into the chunk/file Parquet files of one template, one row group per table."""

    def __init__(self, root: Path, template: str, schema: pa.Schema, limit_mb: float, chunks_size: int):
        self.root, self.template, self.schema = root, template, schema
        self.rolling = _RollingFiles(limit_mb, chunks_size)
        self.writer: pq.ParquetWriter | None = None
        self.count = 0

    def write(self, table: pa.Table) -> tuple[int, int]:
        chunk, file, new = self.rolling.place(table.nbytes)
        if new:
            self.close()
            path = self.root / self.template.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, self.schema, **PARQUET)
            self.count += 1
        self.writer.write_table(table, row_group_size=max(table.num_rows, 1))
        return chunk, file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _episode_order(ds: Dataset) -> list[dict[str, Any]]:
    logs = ds.logs.to_dicts()
    unknown = sorted({r["split"] for r in logs} - set(SPLIT_ORDER))
    if unknown:
        raise DawnDataError(ds.root / "meta" / "logs.parquet", f"unknown splits {unknown}")
    return sorted(logs, key=lambda r: (SPLIT_ORDER.index(r["split"]), r["log_id"]))


def _check_exportable(ds: Dataset, logs: list[dict[str, Any]]) -> tuple[int, str]:
    info_path = ds.root / "meta" / "info.json"
    if not logs:
        raise DawnDataError(ds.root / "meta" / "logs.parquet", "the dataset has no logs to export")
    if abs(ds.fps - round(ds.fps)) > 1e-9 or round(ds.fps) < 1:
        raise DawnDataError(
            info_path, f"LeRobot datasets need a whole frame rate, this one has {ds.fps:g} Hz"
        )
    cameras = sorted({r["camera"] for r in logs})
    if len(cameras) > 1:
        raise DawnDataError(
            info_path, f"LeRobot needs the same cameras in every episode, the logs use {', '.join(cameras)}"
        )
    return int(round(ds.fps)), cameras[0]


def _episode_table(
    frames: pl.DataFrame,
    features: dict[str, dict[str, Any]],
    schema: pa.Schema,
    fps: int,
    episode: int,
    first_index: int,
    task_index: list[int],
) -> tuple[pa.Table, dict[str, np.ndarray]]:
    """The data rows of one episode and the values its statistics are computed on."""
    n = frames.height
    pose = frames.select(POSE_COLUMNS).to_numpy().astype(np.float64)
    local = pose.copy()
    local[:, :3] -= pose[0, :3]
    values = {
        "observation.state": frames.select(STATE_COLUMNS).cast(pl.Float64).to_numpy(),
        "observation.ego_pose": local,
        "observation.driving_command": frames["driving_command"].fill_null(3).to_numpy(),
        "observation.timestamp_us": frames["timestamp_us"].to_numpy(),
        "action": next_step_actions(pose),
        "timestamp": np.arange(n, dtype=np.float64) / fps,
        "frame_index": np.arange(n),
        "episode_index": np.full(n, episode),
        "index": first_index + np.arange(n),
        "task_index": np.asarray(task_index),
    }
    columns = [_column(values[name], features[name]) for name in schema.names]
    # Statistics describe the stored values: float32 columns after their rounding.
    stored = {k: np.asarray(v, dtype=features[k]["dtype"]) for k, v in values.items()}
    return pa.Table.from_arrays(columns, schema=schema), stored


def _episode_stats_columns(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    return {
        f"stats/{key}/{name}": np.asarray(s[name]).tolist()
        for key, s in stats.items()
        for name in fmt.STAT_NAMES
    }


def export_lerobot(
    dataset: str | Path,
    out: str | Path,
    options: ExportOptions | None = None,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
) -> ExportSummary:
    """Write the unified dataset at `dataset` as a LeRobot v3.0 dataset at `out`.

    The result appears at `out` only when complete; `progress(stage, done, total)` reports each log.
    """
    options = options or ExportOptions()
    if options.tasks not in TASK_SOURCES:
        raise ValueError(f"tasks must be one of {TASK_SOURCES}, got {options.tasks!r}")
    ds = Dataset(dataset)
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    if out.resolve() == ds.root.resolve():
        raise ValueError(f"{out}: the export must go to another folder than the dataset")
    logs = _episode_order(ds)
    fps, camera = _check_exportable(ds, logs)
    width, height = ds.image_size
    video_key = f"observation.images.{camera}"
    features = features_for(camera, width, height)
    schema = fmt.data_schema(features)
    report = progress or (lambda stage, done, total: None)

    with staged_folder(out) as root:
        data = _ParquetFiles(root, fmt.DATA_PATH, schema, options.data_file_mb, options.chunks_size)
        tasks: dict[str, int] = {}
        episodes: list[dict[str, Any]] = []
        all_values: dict[str, list[np.ndarray]] = {}
        video_parts: list[dict[str, np.ndarray]] = []
        total = 0
        try:
            for e, log in enumerate(logs):
                lid = log["log_id"]
                frames = ds.frames(log_id=lid).sort("frame_index")
                if frames.height != log["num_frames"] or frames.height == 0:
                    raise DawnDataError(
                        ds.root / "data",
                        f"log {lid} has {frames.height} frames, logs.parquet says {log['num_frames']}",
                    )
                names = frame_tasks(frames, options.tasks)
                for name in names:
                    tasks.setdefault(name, len(tasks))
                table, values = _episode_table(
                    frames, features, schema, fps, e, total, [tasks[t] for t in names]
                )
                chunk, file = data.write(table)
                stats = {k: numeric_stats(v) for k, v in values.items()}
                video = ds.video_path(lid, camera)
                with VideoReader(video) as reader:
                    stats[video_key] = video_stats(
                        reader.read(sample_positions(frames.height)), frames.height
                    )
                video_parts.append(stats[video_key])
                for k, v in values.items():
                    all_values.setdefault(k, []).append(v)
                episodes.append(
                    {
                        "episode_index": e,
                        "tasks": list(dict.fromkeys(names)),
                        "length": frames.height,
                        "data/chunk_index": chunk,
                        "data/file_index": file,
                        "dataset_from_index": total,
                        "dataset_to_index": total + frames.height,
                        "video": video,
                        "stats": stats,
                        "log_id": lid,
                        "split": log["split"],
                        "origin": frames.select(POSE_COLUMNS[:3]).row(0),
                        "resample_gaps": log["resample_gaps"],
                    }
                )
                total += frames.height
                report("frames", e + 1, len(logs))
        finally:
            data.close()

        video_files = _write_videos(root, video_key, episodes, fps, options, report)
        _write_episodes(root, episodes, video_key, options)
        _write_tasks(root, tasks)
        stats = {k: numeric_stats(np.concatenate(v)) for k, v in all_values.items()}
        stats[video_key] = combine(video_parts)
        (root / fmt.STATS_PATH).write_text(
            json.dumps({k: to_json(v) for k, v in stats.items()}, indent=2) + "\n", encoding="utf-8"
        )
        features[video_key]["info"] = _video_info(
            root / fmt.VIDEO_PATH.format(video_key=video_key, chunk_index=0, file_index=0)
        )
        info = {
            "codebase_version": fmt.CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(episodes),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": options.chunks_size,
            "data_files_size_in_mb": options.data_file_mb,
            "video_files_size_in_mb": options.video_file_mb,
            "fps": fps,
            "splits": _split_ranges(episodes),
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH,
            "features": features,
        }
        (root / fmt.INFO_PATH).write_text(json.dumps(info, indent=4) + "\n", encoding="utf-8")
        _write_card(root, ds, info, video_key)
    return ExportSummary(out, len(episodes), total, len(tasks), data.count, video_files)


def _write_videos(
    root: Path,
    video_key: str,
    episodes: list[dict[str, Any]],
    fps: int,
    options: ExportOptions,
    report: Callable[[str, int, int], None],
) -> int:
    """Group the logs' videos into files under the size limit and join each group."""
    rolling = _RollingFiles(options.video_file_mb, options.chunks_size)
    groups: list[list[dict[str, Any]]] = []
    for ep in episodes:
        chunk, file, new = rolling.place(ep["video"].stat().st_size)
        if new:
            groups.append([])
        ep["video_chunk"], ep["video_file"] = chunk, file
        groups[-1].append(ep)
    done = 0
    for group in groups:
        path = root / fmt.VIDEO_PATH.format(
            video_key=video_key, chunk_index=group[0]["video_chunk"], file_index=group[0]["video_file"]
        )
        counts = concat_mp4([ep["video"] for ep in group], path, fps)
        offset = 0
        for ep, n in zip(group, counts):
            if n != ep["length"]:
                raise DawnDataError(ep["video"], f"{n} video frames, the log has {ep['length']} frames")
            # Whole frames, divided once: a boundary is exactly where frame `offset` starts.
            ep["from_timestamp"] = offset / fps
            ep["to_timestamp"] = (offset + n) / fps
            offset += n
        done += len(group)
        report("videos", done, len(episodes))
    return len(groups)


def _write_episodes(
    root: Path, episodes: list[dict[str, Any]], video_key: str, options: ExportOptions
) -> None:
    rows = []
    for ep in episodes:
        rows.append(
            {
                "episode_index": ep["episode_index"],
                "tasks": ep["tasks"],
                "length": ep["length"],
                "data/chunk_index": ep["data/chunk_index"],
                "data/file_index": ep["data/file_index"],
                "dataset_from_index": ep["dataset_from_index"],
                "dataset_to_index": ep["dataset_to_index"],
                f"videos/{video_key}/chunk_index": ep["video_chunk"],
                f"videos/{video_key}/file_index": ep["video_file"],
                f"videos/{video_key}/from_timestamp": ep["from_timestamp"],
                f"videos/{video_key}/to_timestamp": ep["to_timestamp"],
                **_episode_stats_columns(ep["stats"]),
            }
        )
    # Each row also says which episodes file holds it; the same size limit as the data files applies.
    rolling = _RollingFiles(options.data_file_mb, options.chunks_size)
    placed: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for row, ep in zip(rows, episodes):
        chunk, file, _ = rolling.place(len(json.dumps(row)))
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = chunk, file
        # Beyond LeRobot's own columns: where the episode comes from, and its pose origin.
        row["log_id"], row["split"], row["resample_gaps"] = ep["log_id"], ep["split"], ep["resample_gaps"]
        row.update(zip(("ego_origin_x", "ego_origin_y", "ego_origin_z"), map(float, ep["origin"])))
        placed.setdefault((chunk, file), []).append(row)
    for (chunk, file), part in placed.items():
        path = root / fmt.EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(
            pa.Table.from_pylist(part, schema=_episodes_schema(part[0], video_key)), path, **PARQUET
        )


def _episodes_schema(row: dict[str, Any], video_key: str) -> pa.Schema:
    """Column types as LeRobot's own writer leaves them (int64 indices, float64 timestamps and stats)."""
    fields = []
    for name, value in row.items():
        if name == "tasks":
            typ = pa.list_(pa.string())
        elif name in ("log_id", "split"):
            typ = pa.string()
        elif name == "resample_gaps":
            typ = pa.int32()
        elif name.startswith("ego_origin_") or (
            name.startswith(f"videos/{video_key}/") and name.endswith("_timestamp")
        ):
            typ = pa.float64()
        elif name.startswith("stats/"):
            depth = np.asarray(value).ndim
            typ = pa.int64() if name.endswith("/count") else pa.float64()
            for _ in range(depth):
                typ = pa.list_(typ)
        else:
            typ = pa.int64()
        fields.append(pa.field(name, typ))
    return pa.schema(fields)


def _write_tasks(root: Path, tasks: dict[str, int]) -> None:
    table = pa.table(
        {"task_index": list(tasks.values()), "task": list(tasks.keys())}, schema=fmt.tasks_schema()
    )
    pq.write_table(table, root / fmt.TASKS_PATH, **PARQUET)


def _split_ranges(episodes: list[dict[str, Any]]) -> dict[str, str]:
    """info.json splits as LeRobot writes them: split -> "first:end" episode range."""
    ranges: dict[str, list[int]] = {}
    for ep in episodes:
        r = ranges.setdefault(ep["split"], [ep["episode_index"], ep["episode_index"] + 1])
        r[1] = ep["episode_index"] + 1
    return {k: f"{a}:{b}" for k, (a, b) in ranges.items()}


def _video_info(path: Path) -> dict[str, Any]:
    """The `info` LeRobot records for a video feature, read from the written file."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        rate = float(s.base_rate or s.average_rate)
        return {
            "video.height": s.height,
            "video.width": s.width,
            "video.codec": s.codec_context.codec.canonical_name,
            "video.pix_fmt": s.codec_context.pix_fmt,
            "video.fps": int(rate) if rate.is_integer() else rate,
            "video.channels": 3,
            "has_audio": bool(c.streams.audio),
            "is_depth_map": False,
        }


def _write_card(root: Path, ds: Dataset, info: dict[str, Any], video_key: str) -> None:
    header = {
        "tags": ["LeRobot", "driving", "autonomous-driving"],
        "task_categories": ["robotics"],
        "configs": [{"config_name": "default", "data_files": "data/*/*.parquet"}],
    }
    splits = ", ".join(f"{k} episodes {v}" for k, v in info["splits"].items())
    body = f"""
# Driving logs as a LeRobot dataset

Exported by `dawn-data export lerobot` from a unified driving dataset ({", ".join(ds.info["sources"])}):
{info["total_episodes"]} episodes (one per log), {info["total_frames"]} frames at {info["fps"]} Hz,
{info["total_tasks"]} tasks; {splits}. LeRobot dataset format {fmt.CODEBASE_VERSION}.

```python
from lerobot.datasets.lerobot_dataset import LeRobotDataset
dataset = LeRobotDataset("local/driving", root="path/to/this/folder")
```

## Features

- `{video_key}`: the front camera, H.264.
- `observation.state`: ego vx, vy (m/s), ax, ay (m/s^2), yaw rate (rad/s) in the ego frame (x forward,
  y left), as known at the frame; NaN where the source has no value.
- `observation.ego_pose`: x, y, z (m) and yaw (rad) in the global frame, the position taken from the
  episode's first one; meta/episodes holds that origin (`ego_origin_x`, `ego_origin_y`, `ego_origin_z`).
- `observation.driving_command`: 0 left, 1 straight, 2 right, 3 unknown. Sources that record no command
  (nuScenes) have it derived from the recorded future path, as the nuScenes planning benchmarks do.
- `observation.timestamp_us`: the source timestamp (µs); `timestamp` is the frame's place in the episode
  (frame_index / fps), which is where it sits in the video.
- `action`: dx, dy (m), dyaw (rad) from this frame to the next one, in this frame's ego frame: a label
  derived from the next frame, NaN on each episode's last frame. Chunks of future actions come from
  LeRobot's `delta_timestamps`.
- task: the frame's caption where it has one, else its driving command in words.

`meta/episodes` also names each episode's source `log_id` and `split`, and its `resample_gaps`: time slots
the source had no frame for; where a log has one, the step from one frame to the next is longer there.
"""
    write_card(root / "README.md", header, body)
