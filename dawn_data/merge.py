"""`dawn-data merge`: join the shards of one conversion (or compatible datasets) into one dataset.

Merging re-stages every log of the inputs as finished parts and publishes them with the same
writer the converter uses, so merging all N shards of a run gives the same frames, logs and
videos as the unsharded run.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.schema import arrow_schema
from dawn_data.writer import DatasetWriter, write_json_atomic, write_table_atomic

_MUST_AGREE = ("schema_version", "fps", "image_width", "image_height", "video_codec")


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def merge(
    inputs: list[Path],
    out: Path,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Merge datasets with disjoint logs into `out`; shards of one run must all be present."""
    if not inputs:
        raise ValueError("merge needs at least one input dataset")
    datasets = [Dataset(p) for p in inputs]
    first = datasets[0].info
    for ds in datasets[1:]:
        for key in _MUST_AGREE:
            if ds.info[key] != first[key]:
                raise DawnDataError(
                    ds.root / "meta" / "info.json", f"{key} {ds.info[key]!r} != {first[key]!r} of {inputs[0]}"
                )
    shards = [ds.info.get("shard") for ds in datasets]
    if any(shards):
        fingerprints = {ds.info["source_fingerprint"] for ds in datasets}
        counts = {s.split("/")[1] for s in shards if s}
        if None in shards or len(fingerprints) > 1 or len(counts) > 1:
            raise DawnDataError(
                inputs[0], "inputs mix shards of different conversions (or shards and full datasets)"
            )
        n = int(counts.pop())
        present = sorted(int(s.split("/")[0]) for s in shards)
        # Shard 0 holds the first log, whose camera calibration info.json reports.
        datasets.sort(key=lambda d: int(d.info["shard"].split("/")[0]))
        if present != list(range(n)):
            raise DawnDataError(
                inputs[0], f"shards {present} given, a run of {n} shards needs 0..{n - 1} exactly once"
            )
    seen: dict[str, Path] = {}
    for ds in datasets:
        for log_id in ds.log_ids:
            if log_id in seen:
                raise DawnDataError(ds.root, f"log {log_id} is also in {seen[log_id]}")
            seen[log_id] = ds.root

    writer = DatasetWriter(out, overwrite=overwrite)
    try:
        cameras: dict = {}
        skipped: dict = {}
        sources: list[str] = []
        merged = 0
        for ds in datasets:
            cameras.update({k: v for k, v in ds.info["camera_calibration"].items() if k not in cameras})
            skipped.update(ds.info.get("skipped_logs") or {})
            sources += [s for s in ds.info["sources"] if s not in sources]
            frames = pq.read_table([str(p) for p in ds.frames_files], schema=arrow_schema("frames"))
            logs = pq.read_table(ds.root / "meta" / "logs.parquet", schema=arrow_schema("logs"))
            for row_index, row in enumerate(logs.to_pylist()):
                if progress is not None:
                    progress(merged, len(seen))
                merged += 1
                lid = row["log_id"]
                parts = writer.parts(lid)
                _link_or_copy(ds.video_path(lid, row["camera"]), parts.video(row["camera"]))
                if row["has_map"]:
                    _link_or_copy(ds.map_path(lid), parts.map)
                write_table_atomic(frames.filter(pc.equal(frames["log_id"], lid)), parts.frames)
                write_table_atomic(logs.slice(row_index, 1), parts.log_row)
                write_json_atomic(
                    {"log_id": lid, "source_log": row["source_log"], "frames": row["num_frames"]}, parts.done
                )
        if progress is not None:
            progress(merged, len(seen))
        info = {k: first[k] for k in ("fps", "image_width", "image_height", "video_codec")}
        fingerprints = sorted({ds.info["source_fingerprint"] for ds in datasets})
        info.update(
            sources=sources,
            source_fingerprint=fingerprints[0] if len(fingerprints) == 1 else "+".join(fingerprints),
            cameras=sorted(cameras),
            camera_calibration=cameras,
            skipped_logs=dict(sorted(skipped.items())),
            shard=None,
        )
        return writer.publish(info)
    except BaseException:
        writer.abort()
        raise
