"""Training windows of a unified dataset and what each one supervises: ego status, command, future poses.

Everything here is read once from the frames table into NumPy arrays aligned with the window table, so
data loading during training is indexing, not Parquet reads.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import polars as pl

from dawn_data.commands import UNKNOWN
from dawn_data.dataset import Dataset
from dawn_data.ego_status import status_vector
from dawn_data.errors import DawnDataError
from dawn_data.targets import future_trajectory

_INDEX_NAME = re.compile(r"^windows-h(\d+)-f(\d+)-s(\d+)\.parquet$")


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


@dataclass
class WindowTargets:
    """Per-window conditions and planning targets, row i belonging to window i of the table given."""

    # (N, E + 3 P) float32: the features at the anchor frame, then P past poses (x, y, yaw) in the anchor's
    # ego frame, oldest first; NaN where the source has no value or the log starts too late
    ego_status: np.ndarray
    command: np.ndarray  # (N,) int64 driving command at the anchor (UNKNOWN when missing)
    trajectory: np.ndarray  # (N, H, 3) float32 future (x, y, yaw) in the anchor's ego frame

    def rows(self, idx: np.ndarray | list[int]) -> dict[str, np.ndarray]:
        return {
            "ego_status": self.ego_status[idx],
            "command": self.command[idx],
            "trajectory": self.trajectory[idx],
        }


def window_targets(
    dataset: Dataset, windows: pl.DataFrame, ego_features: list[str], poses: int, history_poses: int = 0
) -> WindowTargets:
    """Anchor conditions, ``history_poses`` past poses and the next ``poses`` poses of every window."""
    cols = ["log_id", "frame_index", "ego_x", "ego_y", "ego_yaw", "driving_command", *ego_features]
    missing = [c for c in ego_features if c not in dataset.scan_frames().collect_schema().names()]
    if missing:
        raise DawnDataError(dataset.root, f"frames table has no ego feature column(s) {missing}")
    frames = dataset.scan_frames().select(cols).collect().sort("log_id", "frame_index")
    n = windows.height
    e = len(ego_features)
    ego = np.full((n, e + 3 * history_poses), np.nan, dtype=np.float32)
    command = np.full(n, UNKNOWN, dtype=np.int64)
    traj = np.full((n, poses, 3), np.nan, dtype=np.float32)
    logs = {k[0]: part for k, part in frames.group_by("log_id", maintain_order=True)}
    win_logs = windows["log_id"].to_list()
    anchors = windows["anchor_frame"].to_numpy()
    for i, (log_id, anchor) in enumerate(zip(win_logs, anchors)):
        part = logs.get(log_id)
        if part is None:
            raise DawnDataError(
                dataset.root, f"window of log {log_id!r} but the frames table has no such log"
            )
        if i == 0 or win_logs[i - 1] != log_id:
            pose = part.select("ego_x", "ego_y", "ego_yaw").to_numpy()
            feats = part.select(ego_features).to_numpy().astype(np.float32)  # nulls become NaN
            cmds = part["driving_command"].fill_null(UNKNOWN).to_numpy().astype(np.int64)
        ego[i] = status_vector(feats, pose, int(anchor), history_poses)
        command[i] = cmds[anchor]
        n_future = min(poses, len(pose) - 1 - int(anchor))
        if n_future > 0:
            traj[i, :n_future] = future_trajectory(pose, int(anchor), n_future)
    return WindowTargets(ego_status=ego, command=command, trajectory=traj)
