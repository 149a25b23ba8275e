"""What each window supervises and is conditioned on, derived from the frames table (never stored).

The planning target is the ego's future poses in the anchor frame; the conditions are the ego status at
the anchor (`dawn_data.ego_status`) and the driving command. `window_targets` reads them once for every
window of a table into NumPy arrays aligned with it, so data loading is indexing, not Parquet reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from dawn_data.commands import UNKNOWN
from dawn_data.dataset import Dataset
from dawn_data.ego_status import status_vector
from dawn_data.errors import DawnDataError
from dawn_data.geometry import poses_in_frame, wrap_angle

__all__ = [  # the frame maths lives in geometry
    "WindowTargets",
    "future_trajectory",
    "poses_in_frame",
    "window_targets",
    "wrap_angle",
]


def future_trajectory(ego: np.ndarray, anchor: int, num_poses: int, step: int = 1) -> np.ndarray:
    """Future poses of one log's ego path (rows: x, y, yaw global) after `anchor`, in its frame.

    `step` frames between poses (1 at 2 Hz = 0.5 s). Returns (num_poses, 3); raises if the log
    ends too early, since windows are built so that it never does.
    """
    idx = anchor + step * np.arange(1, num_poses + 1)
    if idx[-1] >= len(ego):
        raise IndexError(f"anchor {anchor} + {num_poses} poses runs past the log ({len(ego)} frames)")
    ox, oy, oyaw = ego[anchor]
    return poses_in_frame(ego[idx, 0], ego[idx, 1], ego[idx, 2], ox, oy, oyaw)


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
