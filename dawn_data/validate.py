"""`dawn-data validate`: every way a dataset can disagree with its schema and with itself."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from dawn_data.card import card_problems
from dawn_data.schema import SCHEMA_VERSION, arrow_schema, field_names
from dawn_data.video import VideoReader
from dawn_data.windows import windows_for_log

_INDEX_NAME = re.compile(r"^windows-h(\d+)-f(\d+)-s(\d+)\.parquet$")


def _schema_problems(path: Path, actual: pa.Schema, expected: pa.Schema) -> list[str]:
    problems = []
    names = actual.names
    if names != expected.names:
        missing = [n for n in expected.names if n not in names]
        extra = [n for n in names if n not in expected.names]
        problems.append(f"{path}: columns differ from the schema (missing {missing}, unexpected {extra})")
    for f in expected:
        if f.name in names:
            a = actual.field(f.name)
            if not a.type.equals(f.type):
                problems.append(f"{path}: column {f.name} has type {a.type}, schema says {f.type}")
    return problems


def _read(path: Path, schema_name: str, problems: list[str]) -> pa.Table | None:
    if not path.exists():
        problems.append(f"{path}: missing")
        return None
    try:
        table = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one problem to report
        problems.append(f"{path}: unreadable Parquet ({e})")
        return None
    problems.extend(_schema_problems(path, table.schema, arrow_schema(schema_name)))
    for f in arrow_schema(schema_name):
        if not f.nullable and f.name in table.column_names and table.column(f.name).null_count:
            problems.append(
                f"{path}: column {f.name} has {table.column(f.name).null_count} nulls, schema forbids them"
            )
    return table


def validate(
    root: str | Path, check_videos: bool = True, progress: Callable[[int, int], None] | None = None
) -> list[str]:
    """All problems found in the dataset at `root` (empty list = valid); `progress(done, total)` per log."""
    root = Path(root)
    problems: list[str] = []
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        return [f"{info_path}: missing (not a unified dataset)"]
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        return [f"{info_path}: invalid JSON ({e})"]
    missing = [k for k in field_names("info") if k not in info]
    if missing:
        problems.append(f"{info_path}: missing keys {missing}")
        return problems
    if info["schema_version"] != SCHEMA_VERSION:
        problems.append(f"{info_path}: schema_version {info['schema_version']} != {SCHEMA_VERSION}")

    logs = _read(root / "meta" / "logs.parquet", "logs", problems)
    frame_tables = [_read(root / f, "frames", problems) for f in info["frames_files"]]
    on_disk = sorted(str(p.relative_to(root)) for p in (root / "data").glob("*.parquet"))
    if on_disk != sorted(info["frames_files"]):
        problems.append(
            f"{root / 'data'}: files {on_disk} differ from info.json frames_files {info['frames_files']}"
        )
    if logs is None or any(t is None for t in frame_tables) or problems:
        return problems

    frames = pa.concat_tables(frame_tables) if frame_tables else arrow_schema("frames").empty_table()
    log_ids = frames.column("log_id").to_numpy(zero_copy_only=False)
    frame_index = frames.column("frame_index").to_numpy()
    keys = list(zip(log_ids, frame_index))
    if keys != sorted(keys):
        problems.append(f"{root / 'data'}: frames are not sorted by (log_id, frame_index)")
    if info["num_frames"] != frames.num_rows:
        problems.append(
            f"{info_path}: num_frames {info['num_frames']} but the frames table has {frames.num_rows}"
        )
    if info["num_logs"] != logs.num_rows:
        problems.append(f"{info_path}: num_logs {info['num_logs']} but logs.parquet has {logs.num_rows}")

    log_rows = logs.to_pylist()
    listed = [r["log_id"] for r in log_rows]
    if len(set(listed)) != len(listed):
        problems.append(f"{root / 'meta' / 'logs.parquet'}: duplicate log ids")
    unknown = sorted(set(log_ids) - set(listed))
    if unknown:
        problems.append(f"{root / 'data'}: frames of logs not in logs.parquet: {unknown[:5]}")
    t_all = frames.column("timestamp_us").to_numpy()
    split_all = frames.column("split").to_numpy(zero_copy_only=False)
    starts = {}
    uniq, first_pos, counts = np.unique(log_ids, return_index=True, return_counts=True)
    for lid, pos, cnt in zip(uniq, first_pos, counts):
        starts[lid] = (int(pos), int(cnt))
    width, height = info["image_width"], info["image_height"]
    for done, row in enumerate(log_rows):
        if progress is not None:
            progress(done, len(log_rows))
        lid = row["log_id"]
        pos, cnt = starts.get(lid, (0, 0))
        if cnt != row["num_frames"]:
            problems.append(
                f"log {lid}: logs.parquet says {row['num_frames']} frames, frames table has {cnt}"
            )
        fi = frame_index[pos : pos + cnt]
        if cnt and not np.array_equal(fi, np.arange(cnt)):
            problems.append(f"log {lid}: frame_index is not 0..{cnt - 1} without holes")
        wrong_split = sorted(set(split_all[pos : pos + cnt]) - {row["split"]})
        if wrong_split:
            problems.append(f"log {lid}: frames say split {wrong_split}, logs.parquet says {row['split']!r}")
        if cnt > 1 and np.any(np.diff(t_all[pos : pos + cnt]) <= 0):
            problems.append(f"log {lid}: timestamps are not strictly increasing")
        if row["camera"] not in info["cameras"]:
            problems.append(f"log {lid}: camera {row['camera']} not listed in info.json cameras")
        video = root / "videos" / row["camera"] / f"{lid}.mp4"
        if check_videos:
            if not video.exists():
                problems.append(f"{video}: missing")
            else:
                try:
                    with VideoReader(video) as reader:
                        n = reader.count_frames()
                        s = reader._stream
                        if (s.width, s.height) != (width, height):
                            problems.append(
                                f"{video}: size {s.width}x{s.height}, info.json says {width}x{height}"
                            )
                    if n != row["num_frames"]:
                        problems.append(f"{video}: {n} video frames, log has {row['num_frames']} frames")
                except Exception as e:  # noqa: BLE001
                    problems.append(f"{video}: unreadable video ({e})")
        map_path = root / "maps" / f"{lid}.parquet"
        if row["has_map"] != map_path.exists():
            problems.append(
                f"{map_path}: has_map is {row['has_map']} but the file "
                + ("is missing" if row["has_map"] else "exists")
            )
        elif row["has_map"]:
            table = _read(map_path, "maps", problems)
            if table is not None:
                try:
                    geoms = shapely.from_wkb(table.column("geometry").to_pylist())
                    bad = [
                        i
                        for i, g in enumerate(geoms)
                        if g.geom_type not in ("Polygon", "MultiPolygon") or not g.is_valid
                    ]
                    if bad:
                        problems.append(f"{map_path}: {len(bad)} geometries are not valid polygons")
                except shapely.errors.GEOSException as e:
                    problems.append(f"{map_path}: invalid WKB ({e})")
    if progress is not None:
        progress(len(log_rows), len(log_rows))
    for video in (root / "videos").glob("*/*.mp4"):
        if video.stem not in starts and video.stem not in set(listed):
            problems.append(f"{video}: video of a log that is not in logs.parquet")

    splits = {r["log_id"]: r["split"] for r in log_rows}
    for path in sorted((root / "index").glob("*.parquet")):
        m = _INDEX_NAME.match(path.name)
        if not m:
            problems.append(f"{path}: unexpected file in index/")
            continue
        h, f, s = map(int, m.groups())
        table = _read(path, "windows", problems)
        if table is None:
            continue
        got = table.to_pylist()
        expected = []
        for lid in listed:
            pos, cnt = starts.get(lid, (0, 0))
            for a in windows_for_log(t_all[pos : pos + cnt], info["fps"], h, f, s):
                expected.append((f"{lid}/{a:05d}", lid, a, a - h + 1, a + f, splits[lid]))
        actual = [
            (r["window_id"], r["log_id"], r["anchor_frame"], r["first_frame"], r["last_frame"], r["split"])
            for r in got
        ]
        if sorted(actual) != sorted(expected):
            extra = len(set(actual) - set(expected))
            lacking = len(set(expected) - set(actual))
            problems.append(
                f"{path}: {extra} windows that should not exist, {lacking} missing (re-run dawn-data index)"
            )
    problems.extend(card_problems(root))
    leftovers = [p for p in root.rglob(".*.tmp")]
    if leftovers:
        problems.append(f"{leftovers[0]}: temporary file left behind ({len(leftovers)} in all)")
    return problems
