"""Planning targets derived from the frames table (never stored): future poses in the anchor frame."""

from __future__ import annotations

import numpy as np

from dawn_data.geometry import poses_in_frame, wrap_angle

__all__ = ["future_trajectory", "poses_in_frame", "wrap_angle"]  # the frame maths lives in geometry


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
