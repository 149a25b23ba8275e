"""Agents' boxes and map polygons of the frames table moved into a window's anchor frame.

The anchor frame is the ego frame of one pose (ox, oy, oyaw) of the global map frame: x forward, y left,
metres; yaw counter-clockwise, radians. `WindowDataset` (agents, BEV raster) and the evaluation scenes
read boxes and polygons through these two functions, so a planner trained on the dataset and the
metrics see the same geometry.
"""

from __future__ import annotations

import numpy as np
import shapely

from dawn_data.geometry import rotate_to_ego, to_ego_frame, wrap_angle

MAP_LAYERS = ("drivable_area", "lane", "intersection")
MAP_CLIP_M = 150.0  # map polygons are clipped to this square around the anchor

# columns of a box array
BOX_X, BOX_Y, BOX_YAW, BOX_LENGTH, BOX_WIDTH, BOX_VX, BOX_VY = range(7)


def boxes_in_frame(
    agents: list | None, ox: float, oy: float, oyaw: float, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame's agent structs (global frame, as the frames table stores them) -> the boxes within
    `radius` metres of (ox, oy), in that pose's frame.

    Returns track ids (N,) and categories (N,) as object arrays of str, and boxes (N, 7) float64 with
    the columns BOX_X ... BOX_VY (velocity NaN where the source has none), in the stored order.
    """
    if not agents:
        return np.empty(0, dtype=object), np.empty(0, dtype=object), np.empty((0, 7))
    raw = np.array(
        [
            [
                a["x"],
                a["y"],
                a["yaw"],
                a["length"],
                a["width"],
                np.nan if a["vx"] is None else a["vx"],
                np.nan if a["vy"] is None else a["vy"],
            ]
            for a in agents
        ],
        dtype=np.float64,
    )
    keep = np.hypot(raw[:, 0] - ox, raw[:, 1] - oy) <= radius
    raw = raw[keep]
    box = np.empty_like(raw)
    box[:, BOX_X], box[:, BOX_Y] = to_ego_frame(raw[:, 0], raw[:, 1], ox, oy, oyaw)
    box[:, BOX_YAW] = wrap_angle(raw[:, 2] - oyaw)
    box[:, BOX_LENGTH] = raw[:, 3]
    box[:, BOX_WIDTH] = raw[:, 4]
    box[:, BOX_VX], box[:, BOX_VY] = rotate_to_ego(raw[:, 5], raw[:, 6], oyaw)
    idx = np.flatnonzero(keep)
    return (
        np.array([agents[i]["track_id"] for i in idx], dtype=object),
        np.array([agents[i]["category"] for i in idx], dtype=object),
        box,
    )


def geoms_in_frame(geoms: list, ox: float, oy: float, oyaw: float, clip: float) -> list:
    """Global shapely geometries -> the frame of pose (ox, oy, oyaw), clipped to +-clip metres; the
    empty and zero-area pieces are dropped."""
    if not geoms:
        return []

    def to_frame(xy: np.ndarray) -> np.ndarray:  # (N, 2) global -> (N, 2) local
        return np.stack(to_ego_frame(xy[:, 0], xy[:, 1], ox, oy, oyaw), axis=1)

    local = shapely.transform(np.asarray(geoms, dtype=object), to_frame)
    clipped = shapely.clip_by_rect(local, -clip, -clip, clip, clip)
    return [g for g in clipped if not g.is_empty and g.area > 0]
