"""Writing the unified dataset layout (docs/architecture.md, "The unified dataset") atomically and
resumably.

Everything is written into a staging folder beside the output (`.NAME.partial`). Each log lands
as finished per-log parts (video, frames, log row, map) followed by a `LOG.done` marker, so an
interrupted run can resume by skipping logs that have their marker. `publish` merges the parts
into the final tables, writes meta/info.json and renames the staging folder into place: readers
never see a half-written dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dawn_data import __version__
from dawn_data.schema import SCHEMA_VERSION, arrow_schema, command_convention, provenance
from dawn_data.staging import atomic_path, write_text_atomic

FRAMES_PER_FILE = 200_000
PARQUET_OPTIONS = {"compression": "zstd", "compression_level": 3, "write_statistics": True}


def staging_dir(out: Path) -> Path:
    return out.with_name(f".{out.name}.partial")


def write_table_atomic(table: pa.Table, path: Path) -> None:
    """Write a Parquet file to a temporary sibling and rename it into place."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, **PARQUET_OPTIONS)


def _finite(obj: Any) -> Any:
    """NaN / inf -> None: standard JSON has no such numbers (unknown calibration stays unknown)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_json_atomic(obj: Any, path: Path) -> None:
    write_text_atomic(path, json.dumps(_finite(obj), indent=2, sort_keys=True, allow_nan=False) + "\n")


@dataclass
class LogParts:
    """Where one log's finished pieces live inside the staging folder."""

    root: Path
    log_id: str

    @property
    def frames(self) -> Path:
        return self.root / "parts" / f"{self.log_id}.frames.parquet"

    @property
    def log_row(self) -> Path:
        return self.root / "parts" / f"{self.log_id}.log.parquet"

    @property
    def done(self) -> Path:
        return self.root / "parts" / f"{self.log_id}.done"

    def video(self, camera: str) -> Path:
        return self.root / "videos" / camera / f"{self.log_id}.mp4"

    @property
    def map(self) -> Path:
        return self.root / "maps" / f"{self.log_id}.parquet"


class DatasetWriter:
    """Stages per-log parts and publishes the finished dataset."""

    def __init__(self, out: Path, *, resume: bool = False, overwrite: bool = False) -> None:
        self.out = Path(out)
        self.staging = staging_dir(self.out)
        if self.out.exists() and not overwrite:
            raise FileExistsError(f"{self.out} exists; pass --overwrite to replace it")
        if self.staging.exists() and not resume:
            shutil.rmtree(self.staging)
        (self.staging / "parts").mkdir(parents=True, exist_ok=True)

    def parts(self, log_id: str) -> LogParts:
        return LogParts(self.staging, log_id)

    def is_done(self, log_id: str) -> bool:
        return self.parts(log_id).done.exists()

    def done_summary(self, log_id: str) -> dict[str, Any]:
        return json.loads(self.parts(log_id).done.read_text(encoding="utf-8"))

    def finished_logs(self) -> list[str]:
        return sorted(p.name[: -len(".done")] for p in (self.staging / "parts").glob("*.done"))

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)

    def publish(self, info: dict[str, Any]) -> Path:
        """Merge the parts, write meta/, and move the dataset into place."""
        logs = self.finished_logs()
        parts = [self.parts(log) for log in logs]
        log_table = (
            pa.concat_tables([pq.read_table(p.log_row, schema=arrow_schema("logs")) for p in parts])
            if parts
            else arrow_schema("logs").empty_table()
        )
        write_table_atomic(log_table, self.staging / "meta" / "logs.parquet")

        # Logs are sorted by id, and each part is sorted by frame_index, so concatenating in order
        # gives the (log_id, frame_index) order the schema promises.
        frames_files: list[str] = []
        writer: pq.ParquetWriter | None = None
        rows_in_file = 0
        num_frames = 0
        schema = arrow_schema("frames")
        for p in parts:
            table = pq.read_table(p.frames, schema=schema)
            if writer is None or rows_in_file + table.num_rows > FRAMES_PER_FILE and rows_in_file > 0:
                if writer is not None:
                    writer.close()
                name = f"data/frames-{len(frames_files):05d}.parquet"
                (self.staging / "data").mkdir(exist_ok=True)
                writer = pq.ParquetWriter(self.staging / name, schema, **PARQUET_OPTIONS)
                frames_files.append(name)
                rows_in_file = 0
            writer.write_table(table, row_group_size=max(table.num_rows, 1))
            rows_in_file += table.num_rows
            num_frames += table.num_rows
        if writer is not None:
            writer.close()
        if not frames_files:
            name = "data/frames-00000.parquet"
            write_table_atomic(schema.empty_table(), self.staging / name)
            frames_files.append(name)

        splits: dict[str, dict[str, int]] = {}
        for split, n in zip(
            log_table.column("split").to_pylist(), log_table.column("num_frames").to_pylist()
        ):
            s = splits.setdefault(split, {"logs": 0, "frames": 0})
            s["logs"] += 1
            s["frames"] += n
        full_info = {
            "schema_version": SCHEMA_VERSION,
            "converter_version": __version__,
            "num_logs": log_table.num_rows,
            "num_frames": num_frames,
            "splits": splits,
            "frames_files": frames_files,
            "created_utc": datetime.now(timezone.utc).replace(microsecond=0).isoformat(),
            # what every column of each source may look at, and the driving command's convention
            "provenance": {s: provenance(s) for s in info.get("sources", [])},
            "driving_command_convention": {s: command_convention(s) for s in info.get("sources", [])},
            **info,
        }
        write_json_atomic(full_info, self.staging / "meta" / "info.json")
        # imported here: the card reads the dataset through polars, which conversion workers never use
        # and whose import is a third of a spawned worker's start
        from dawn_data.card import write_dataset_card

        write_dataset_card(self.staging)
        shutil.rmtree(self.staging / "parts")
        if self.out.exists():
            old = self.out.with_name(f".{self.out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(self.out, old)
            os.replace(self.staging, self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.staging, self.out)
        return self.out


def source_fingerprint(payload: dict[str, Any]) -> str:
    """sha256 of a canonical JSON rendering of what a dataset was made from."""
    blob = json.dumps(payload, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)
