"""Causal ego dynamics from a pose sequence, for sources that record poses but no velocities.

Every derivative is a causal one (`geometry.causal_derivative`): the value at a pose uses that
pose and earlier ones only, so converting a log cut after any frame gives the same dynamics for
the frames it keeps. The first pose has no past and gets NaN (written as null), never a value
borrowed from the poses after it.
"""

from __future__ import annotations

import numpy as np

from dawn_data.geometry import causal_derivative, rotate_to_ego

# Polynomial degree of the causal derivatives: the pose and its two predecessors, so that the
# velocity is that at the pose itself, not half a sample earlier as a plain backward difference.
ORDER = 2


def seconds(t_us: np.ndarray) -> np.ndarray:
    """(N,) float seconds since the first of integer microsecond stamps (exact differences)."""
    t_us = np.asarray(t_us, dtype=np.int64)
    return (t_us - (int(t_us[0]) if len(t_us) else 0)) * 1e-6


def causal_ego_dynamics(
    t_s: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, min_step_s: float = 0.0
) -> dict[str, np.ndarray]:
    """Ego-frame velocity, acceleration and yaw rate (keys vx, vy, ax, ay, yaw_rate) at every pose.

    `t_s` (N,) strictly increasing seconds (`seconds` turns microsecond stamps into them); x, y
    global metres; yaw radians (any wrapping).
    Velocity is the causal derivative of the global position, acceleration the causal derivative
    of that velocity (so the first two poses have none), both rotated into the ego frame of the
    pose (x forward, y left); yaw rate is the causal derivative of the unwrapped heading.
    `min_step_s` skips predecessors closer than that in time (poses of several sensors logged a
    few milliseconds apart).
    """
    t = np.asarray(t_s, dtype=np.float64)
    yaw = np.unwrap(np.asarray(yaw, dtype=np.float64))
    xy = np.stack([np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)], axis=1)
    velocity = causal_derivative(t, xy, ORDER, min_step_s)  # (N, 2) global
    acceleration = causal_derivative(t, velocity, ORDER, min_step_s)
    vx, vy = rotate_to_ego(velocity[:, 0], velocity[:, 1], yaw)
    ax, ay = rotate_to_ego(acceleration[:, 0], acceleration[:, 1], yaw)
    return {"vx": vx, "vy": vy, "ax": ax, "ay": ay, "yaw_rate": causal_yaw_rate(t, yaw, min_step_s)}


def causal_yaw_rate(t_s: np.ndarray, yaw: np.ndarray, min_step_s: float = 0.0) -> np.ndarray:
    """(N,) yaw rate (rad/s, counter-clockwise) at every heading (times in seconds) from it and the
    earlier ones."""
    t = np.asarray(t_s, dtype=np.float64)
    return causal_derivative(t, np.unwrap(np.asarray(yaw, dtype=np.float64)), ORDER, min_step_s)


def causal_rate(t_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Causal time derivative (same degree as the dynamics) of samples at times `t_s` seconds."""
    return causal_derivative(np.asarray(t_s, dtype=np.float64), values, ORDER)
