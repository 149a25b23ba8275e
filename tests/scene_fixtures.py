"""Evaluation scenes built by hand for the metric tests."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dawn_model.eval.scenes import Boxes, Scene


def boxes(rows: Sequence[tuple[str, str, Sequence[float]]]) -> Boxes:
    """Boxes from (track, category, (x, y, yaw, length, width)) rows, velocities zero."""
    return Boxes(
        np.array([r[0] for r in rows], dtype=object),
        np.array([r[1] for r in rows], dtype=object),
        np.array([[*r[2], 0.0, 0.0] for r in rows], dtype=np.float64).reshape(-1, 7),
    )


def scene(future: np.ndarray, frames: list[Boxes], window_id: str = "w/00003") -> Scene:
    """A window at rest at the anchor with the given future poses and boxes (anchor frame first)."""
    log, anchor = window_id.split("/")
    return Scene(
        window_id=window_id,
        log_id=log,
        anchor_frame=int(anchor),
        dt=0.5,
        history=np.zeros((4, 3)),
        future=future,
        velocity=np.zeros(2),
        acceleration=np.zeros(2),
        yaw_rate=0.0,
        command=1,
        agents=frames,
        maps={},
        route=np.zeros((1, 3)),
        speeds=np.zeros(4 + len(future)),
    )
