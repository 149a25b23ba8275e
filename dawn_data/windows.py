"""Sliding-window index: H history frames (the last is the anchor) + F future frames per window.

Windows never cross logs and only cover runs of frames that are consecutive in time (no
resampling gap inside), so a log shorter than H + F frames produces none. `build_index` writes an
index; `find_windows` and `select_split` read one back for training, `WindowDataset` and evaluation.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from dawn_data.card import write_dataset_card
from dawn_data.dataset import Dataset, windows_filename
from dawn_data.errors import DawnDataError
from dawn_data.schema import arrow_schema
from dawn_data.writer import write_table_atomic

GAP_FACTOR = 1.5  # a step longer than this many frame periods breaks the run
_INDEX_NAME = re.compile(r"^windows-h(\d+)-f(\d+)-s(\d+)\.parquet$")


def windows_for_log(t_us: np.ndarray, fps: float, history: int, future: int, stride: int) -> list[int]:
    """Anchor frames of one log's windows."""
    n = len(t_us)
    if history < 1 or future < 0 or stride < 1:
        raise ValueError("history >= 1, future >= 0 and stride >= 1 are required")
    span = history + future
    if n < span:
        return []
    broken = np.flatnonzero(np.diff(np.asarray(t_us, dtype=np.int64)) > GAP_FACTOR * 1e6 / fps)
    # break_before[k] = number of gaps between frame 0 and frame k
    gaps_before = np.zeros(n, dtype=np.int64)
    gaps_before[broken + 1] = 1
    gaps_before = np.cumsum(gaps_before)
    anchors = []
    for anchor in range(history - 1, n - future, stride):
        first, last = anchor - history + 1, anchor + future
        if gaps_before[last] == gaps_before[first]:
            anchors.append(anchor)
    return anchors


def build_index(
    dataset: Dataset,
    history: int = 4,
    future: int = 12,
    stride: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Write index/windows-hH-fF-sS.parquet for the dataset; returns its path. `progress(done, total)`
    is called per log."""
    frames = dataset.scan_frames().select("log_id", "frame_index", "timestamp_us").collect()
    splits = dict(zip(dataset.logs["log_id"].to_list(), dataset.logs["split"].to_list()))
    rows: dict[str, list] = {
        k: [] for k in ("window_id", "log_id", "anchor_frame", "first_frame", "last_frame", "split")
    }
    groups = frames.sort("log_id", "frame_index").group_by("log_id", maintain_order=True)
    num_logs = frames["log_id"].n_unique()
    for done, ((log_id,), part) in enumerate(groups):
        if progress is not None:
            progress(done, num_logs)
        for anchor in windows_for_log(part["timestamp_us"].to_numpy(), dataset.fps, history, future, stride):
            rows["window_id"].append(f"{log_id}/{anchor:05d}")
            rows["log_id"].append(log_id)
            rows["anchor_frame"].append(anchor)
            rows["first_frame"].append(anchor - history + 1)
            rows["last_frame"].append(anchor + future)
            rows["split"].append(splits[log_id])
    if progress is not None:
        progress(num_logs, num_logs)
    path = dataset.root / "index" / windows_filename(history, future, stride)
    write_table_atomic(pa.table(rows, schema=arrow_schema("windows")), path)
    write_dataset_card(dataset.root)  # the card lists every window index
    return path


def find_windows(
    dataset: Dataset, history: int, future: int, stride: int | None = None
) -> tuple[pl.DataFrame, int]:
    """The window index with ``history`` and ``future`` frames (the smallest stride unless one is given)."""
    index_dir = dataset.root / "index"
    found = []
    for path in sorted(index_dir.glob("windows-*.parquet")) if index_dir.is_dir() else []:
        m = _INDEX_NAME.match(path.name)
        if m:
            found.append((int(m[1]), int(m[2]), int(m[3])))
    strides = sorted(s for h, f, s in found if h == history and f == future and stride in (None, s))
    if not strides:
        have = ", ".join(f"h{h}-f{f}-s{s}" for h, f, s in found) or "none"
        want = f"--history {history} --future {future}" + (f" --stride {stride}" if stride else "")
        raise DawnDataError(
            index_dir,
            f"no window index with history {history} and future {future} (have: {have}); "
            f"run `dawn-data index {dataset.root} {want}`",
        )
    return dataset.windows(history, future, strides[0]), strides[0]


def select_split(windows: pl.DataFrame, split: str | None) -> pl.DataFrame:
    """Windows of one split (None or "all": every window), in index order."""
    if split in (None, "all"):
        return windows
    out = windows.filter(pl.col("split") == split)
    if out.height == 0:
        raise DawnDataError(
            None, f"the window index has no {split!r} windows (splits: {windows['split'].unique().to_list()})"
        )
    return out
