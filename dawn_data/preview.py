"""`dawn-data preview`: front view with the future trajectory projected on it, plus a BEV inset."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dawn_data.dataset import Dataset
from dawn_data.drawing import (
    GROUND_TRUTH,
    anchor_scene,
    bev_panel,
    contact_sheet,
    draw_path_on_image,
    label,
    write_png,
)
from dawn_data.errors import DawnDataError
from dawn_data.geometry import poses_in_frame
from dawn_data.video import VideoWriter


def annotate_frame(
    ds: Dataset, log_id: str, frames: list[dict], image: np.ndarray, k: int, future: int, drivable: list
) -> np.ndarray:
    """Frame k with its recorded future path on the image and a BEV inset in the top-right corner."""
    K, sensor2ego = ds.camera(log_id)
    ego = np.array([[f["ego_x"], f["ego_y"], f["ego_yaw"]] for f in frames])
    fut = ego[k + 1 : min(len(frames) - 1, k + future) + 1]
    fut = poses_in_frame(fut[:, 0], fut[:, 1], fut[:, 2], *ego[k])
    out = np.ascontiguousarray(image.copy())
    draw_path_on_image(out, fut, K, sensor2ego, GROUND_TRUTH, dots=(255, 255, 0))
    size = out.shape[0] // 2
    out[:size, -size:] = bev_panel(
        anchor_scene(ds, log_id, frames, k, drivable), [(fut, GROUND_TRUTH, 2)], size
    )
    label(out, f"{log_id} #{k}  cmd={frames[k]['driving_command']}  v={frames[k]['ego_vx'] or 0:.1f} m/s")
    return out


def write_preview(root: str | Path, log_id: str, out: str | Path, frames: int = 8, future: int = 8) -> Path:
    """Contact sheet PNG (evenly spaced frames, 2 columns) or an MP4 of every annotated frame."""
    ds = Dataset(root)
    out = Path(out)
    if log_id not in ds.log_ids:
        raise DawnDataError(ds.root / "meta" / "logs.parquet", f"no log {log_id!r} in the dataset")
    if out.suffix.lower() not in (".png", ".mp4"):
        raise ValueError(f"{out}: preview output must end in .png or .mp4")
    rows = ds.frames(log_id=log_id).sort("frame_index").to_dicts()
    drivable = ds.map_polygons(log_id, "drivable_area")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".mp4":
        w, h = ds.image_size
        with VideoWriter(out, ds.fps, w, h) as writer:
            for k, image in enumerate(ds.read_video(log_id, list(range(len(rows))))):
                writer.write(annotate_frame(ds, log_id, rows, image, k, future, drivable))
        return out
    picks = np.unique(np.linspace(0, len(rows) - 1, min(frames, len(rows))).round().astype(int)).tolist()
    images = ds.read_video(log_id, picks)
    tiles = [annotate_frame(ds, log_id, rows, image, k, future, drivable) for k, image in zip(picks, images)]
    write_png(out, contact_sheet(tiles, 2))
    return out
