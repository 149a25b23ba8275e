"""Drawing trajectories and scenes: on the front camera image and as a bird's-eye view.

Everything here works in the ego frame of one anchor pose (x forward, y left); `anchor_scene`
brings a dataset frame's map polygons and agent boxes into that frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from dawn_data.dataset import Dataset
from dawn_data.geometry import box_corners, poses_in_frame
from dawn_data.staging import atomic_path

EGO_LENGTH, EGO_WIDTH = 4.084, 1.85
GROUND_TRUTH = (40, 220, 40)
AGENT = (60, 140, 230)
DRIVABLE = (70, 70, 70)
MODE_COLOURS = [(255, 80, 80), (255, 170, 0), (240, 240, 60), (200, 90, 255), (0, 220, 220), (255, 120, 200)]


def project_ground(points_ego: np.ndarray, K: np.ndarray, sensor2ego: np.ndarray) -> np.ndarray:
    """(N, 3) ego-frame points -> (N, 2) pixels; rows behind the camera come back as NaN."""
    homo = np.c_[points_ego, np.ones(len(points_ego))]
    cam = (np.linalg.inv(sensor2ego) @ homo.T).T[:, :3]
    px = np.full((len(cam), 2), np.nan)
    front = cam[:, 2] > 0.5
    uvw = (K @ cam[front].T).T
    px[front] = uvw[:, :2] / uvw[:, 2:3]
    return px


def draw_path_on_image(
    image: np.ndarray,
    path_ego: np.ndarray,
    K: np.ndarray,
    sensor2ego: np.ndarray,
    colour: tuple[int, int, int],
    thickness: int = 2,
    dots: tuple[int, int, int] | None = None,
) -> None:
    """Draw an (N, >=2) ego-frame ground path on the image in place, from just ahead of the ego."""
    if not len(path_ego):
        return
    ground = np.c_[np.r_[[[2.0, 0.0]], path_ego[:, :2]], np.zeros(len(path_ego) + 1)]
    px = project_ground(ground, K, sensor2ego)
    pts = px[~np.isnan(px).any(axis=1)].round().astype(np.int32)
    cv2.polylines(image, [pts], False, colour, thickness, cv2.LINE_AA)
    for p in pts[1:]:
        cv2.circle(image, (int(p[0]), int(p[1])), thickness + 1, dots or colour, -1, cv2.LINE_AA)


@dataclass
class AnchorScene:
    """Map and agents around one frame, in that frame's ego coordinates."""

    drivable: list[np.ndarray] = field(default_factory=list)  # exterior rings (K, 2)
    agents: list[np.ndarray] = field(default_factory=list)  # footprints (4, 2)
    past: np.ndarray | None = None  # (P, 3) ego path up to the anchor


def anchor_scene(
    ds: Dataset, log_id: str, frames: list[dict], k: int, drivable: list | None = None
) -> AnchorScene:
    """The scene of frame k of a log (`frames` = the log's rows in order) in its ego frame."""
    ego = np.array([[f["ego_x"], f["ego_y"], f["ego_yaw"]] for f in frames[: k + 1]])
    ox, oy, oyaw = ego[k]
    scene = AnchorScene(past=poses_in_frame(ego[:, 0], ego[:, 1], ego[:, 2], ox, oy, oyaw))
    polygons = ds.map_polygons(log_id, "drivable_area") if drivable is None else drivable
    for poly in polygons:
        for g in getattr(poly, "geoms", [poly]):
            ring = np.asarray(g.exterior.coords)
            scene.drivable.append(
                poses_in_frame(ring[:, 0], ring[:, 1], np.zeros(len(ring)), ox, oy, oyaw)[:, :2]
            )
    for a in frames[k]["agents"] or []:
        c = box_corners(a["x"], a["y"], a["yaw"], a["length"], a["width"])
        scene.agents.append(poses_in_frame(c[:, 0], c[:, 1], np.zeros(4), ox, oy, oyaw)[:, :2])
    return scene


def bev_panel(
    scene: AnchorScene,
    paths: list[tuple[np.ndarray, tuple[int, int, int], int]],
    size: int,
    range_m: float = 40.0,
) -> np.ndarray:
    """(size, size, 3) top view, x forward = up: drivable area, past path, `paths` as (poses, colour,
    thickness), then agent boxes and the ego box on top (a following ego's path runs through its
    lead vehicle). `range_m` metres are shown ahead, half of it behind."""
    img = np.full((size, size, 3), 30, np.uint8)
    scale = size / (1.5 * range_m)

    def to_px(xy: np.ndarray) -> np.ndarray:
        return (
            np.stack([size / 2 - xy[:, 1] * scale, size * (2 / 3) - xy[:, 0] * scale], axis=1)
            .round()
            .astype(np.int32)
        )

    for ring in scene.drivable:
        cv2.fillPoly(img, [to_px(ring)], DRIVABLE)
    if scene.past is not None and len(scene.past) > 1:
        cv2.polylines(img, [to_px(scene.past[:, :2])], False, (160, 160, 160), 1, cv2.LINE_AA)
    for poses, colour, thickness in paths:
        if len(poses):
            pts = to_px(np.r_[[[0.0, 0.0]], poses[:, :2]])
            cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA)
            for p in pts[1:]:
                cv2.circle(img, (int(p[0]), int(p[1])), thickness, colour, -1, cv2.LINE_AA)
    for box in scene.agents:
        cv2.fillPoly(img, [to_px(box)], AGENT)
    cv2.fillPoly(img, [to_px(box_corners(0, 0, 0, EGO_LENGTH, EGO_WIDTH))], (240, 240, 240))
    cv2.rectangle(img, (0, 0), (size - 1, size - 1), (200, 200, 200), 1)
    return img


def label(image: np.ndarray, text: str) -> None:
    cv2.putText(
        image, text, (6, image.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
    )


def write_png(path, image: np.ndarray) -> None:
    """RGB image -> PNG, written to a temporary sibling and renamed."""
    with atomic_path(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: PNG could not be written")


def contact_sheet(tiles: list[np.ndarray], columns: int = 2) -> np.ndarray:
    tiles = list(tiles)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)
