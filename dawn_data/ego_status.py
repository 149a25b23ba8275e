"""Ego status: what a planner is told about the ego at a window's anchor frame, read one way everywhere.

The converter writes, per frame, the ego's velocity, acceleration and yaw rate (`EGO_STATUS_COLUMNS`,
ego frame; schemas/frames.json gives each one's provenance per source: measured at the frame's time
or derived from earlier samples only). Every consumer reads them through this module: the window
targets of training and `WindowDataset` (`dawn_data.targets`), the evaluation scenes and baselines,
and the NAVSIM agent adapter, which turns NAVSIM's `AgentInput` into the same frame arrays first
(`navsim_frames`). No consumer fills, smooths or re-derives a value, so a model sees the same
numbers in training, in-repo evaluation and NAVSIM's official evaluation. A value the source lacks
stays NaN (the model's condition encoder flags it as missing).

The ego status vector of a window is the features at the anchor followed by the `history_poses`
poses before it, (x, y, yaw) in the anchor's ego frame, oldest first: nothing after the anchor.
"""

from __future__ import annotations

import numpy as np

from dawn_data.geometry import poses_in_frame
from dawn_data.kinematics import causal_yaw_rate

EGO_STATUS_COLUMNS = ("ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_yaw_rate")


def status_vector(features: np.ndarray, poses: np.ndarray, anchor: int, history_poses: int = 0) -> np.ndarray:
    """(E + 3 P,) float32 ego status of the window anchored at frame `anchor` of one log.

    `features` (F, E) the log's feature columns (NaN where null), `poses` (F, 3) its global
    x, y, yaw. Past poses before the log's first frame are NaN.
    """
    anchor = int(anchor)
    out = np.full(features.shape[1] + 3 * history_poses, np.nan, dtype=np.float32)
    out[: features.shape[1]] = features[anchor]
    if history_poses:
        past = np.arange(anchor - history_poses, anchor)
        have = past >= 0
        rel = np.full((history_poses, 3), np.nan)
        rel[have] = poses_in_frame(*poses[past[have]].T, *poses[anchor])
        out[features.shape[1] :] = rel.reshape(-1)
    return out


def anchor_status(row: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """(velocity (2,), acceleration (2,), yaw rate) of one frames-table row; NaN where null."""

    def value(name: str) -> float:
        v = row.get(name)
        return np.nan if v is None else float(v)

    velocity = np.array([value("ego_vx"), value("ego_vy")])
    acceleration = np.array([value("ego_ax"), value("ego_ay")])
    return velocity, acceleration, value("ego_yaw_rate")


def navsim_frames(
    poses: np.ndarray, velocities: np.ndarray, accelerations: np.ndarray, dt: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM history ego statuses -> (features (H, 5) in EGO_STATUS_COLUMNS order, poses (H, 3)).

    `poses` (H, 3) x, y, heading (NAVSIM gives them in the current frame), `velocities` and
    `accelerations` (H, 2) ego frame, one status every `dt` seconds (NAVSIM's 2 Hz; an agent is not
    told the timestamps). The yaw rate is the converter's: the causal derivative of the headings.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    t = np.arange(len(poses)) * dt
    features = np.column_stack(
        [
            np.asarray(velocities, dtype=np.float64).reshape(-1, 2),
            np.asarray(accelerations, dtype=np.float64).reshape(-1, 2),
            causal_yaw_rate(t, poses[:, 2]),
        ]
    )
    return features, poses
