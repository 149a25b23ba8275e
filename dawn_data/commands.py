"""Driving command derived from the future path, for sources that record none (nuScenes, synth).

Rule (also stated in schemas/frames.json): take the ego position `horizon_s` seconds ahead
(or the last available future pose if the log ends sooner) in the current ego frame; a lateral
offset y >= +2 m is LEFT, y <= -2 m is RIGHT, otherwise STRAIGHT; no future pose at all is UNKNOWN.
This is the rule the nuScenes planning literature (ST-P3, UniAD) uses for its commands.
"""

from __future__ import annotations

import numpy as np

from dawn_data.geometry import to_ego_frame

LEFT, STRAIGHT, RIGHT, UNKNOWN = 0, 1, 2, 3
LATERAL_THRESHOLD_M = 2.0


def commands_from_path(
    t_us: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, horizon_s: float = 3.0
) -> np.ndarray:
    """Command (int8) for every pose of one log's ego path, using only that log's future."""
    t_us = np.asarray(t_us, dtype=np.int64)
    n = len(t_us)
    out = np.full(n, UNKNOWN, dtype=np.int8)
    for i in range(n - 1):
        j = int(np.searchsorted(t_us, t_us[i] + int(horizon_s * 1e6), side="right")) - 1
        j = max(j, i + 1)
        _, ly = to_ego_frame(x[j], y[j], x[i], y[i], yaw[i])
        out[i] = LEFT if ly >= LATERAL_THRESHOLD_M else RIGHT if ly <= -LATERAL_THRESHOLD_M else STRAIGHT
    return out
