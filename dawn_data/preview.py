"""`dawn-data preview`: front view with the future trajectory projected on it, plus a BEV inset; or a
Rerun recording of the whole log."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dawn_data.dataset import Dataset
from dawn_data.drawing import (
    EGO_LENGTH,
    EGO_WIDTH,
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


def write_rrd(root: str | Path, log_id: str, out: str | Path, future: int = 8) -> Path:
    """A Rerun recording of one log over time: camera video (with its pinhole, so paths and boxes are
    drawn into it), ego pose and path, the recorded future path ahead, agent boxes, map polygons,
    speed and captions.

    Entities: world/map/LAYER (static outlines), world/ego_path (static), world/ego (pose per frame)
    with world/ego/box, world/ego/future and world/ego/camera (video frame per frame), world/agents,
    ego/speed, caption. Timelines: `frame` (frame index) and `time` (seconds since the first frame).
    Positions are relative to the log's first ego position, kept as the recording's `origin`.
    """
    from dawn_data import rrd

    rr = rrd.require_rerun()
    ds = Dataset(root)
    if log_id not in ds.log_ids:
        raise DawnDataError(ds.root / "meta" / "logs.parquet", f"no log {log_id!r} in the dataset")
    rows = ds.frames(log_id=log_id).sort("frame_index").to_dicts()
    pose = np.array([[f["ego_x"], f["ego_y"], f["ego_z"], f["ego_yaw"]] for f in rows])
    origin = pose[0, :3].copy()
    t_s = (np.array([f["timestamp_us"] for f in rows]) - rows[0]["timestamp_us"]) / 1e6
    K, sensor2ego = ds.camera(log_id)
    w, h = ds.image_size
    video = ds.video_path(log_id)
    layout = _preview_layout(captions=any(f["caption"] for f in rows))
    with rrd.recording(out, "dawn-data preview", log_id, blueprint=layout) as rec:
        rec.log(
            "origin", rr.TextDocument(f"{log_id}: world = map frame less {origin.tolist()} m"), static=True
        )
        for layer in _map_layers(ds, log_id):
            rings = [np.asarray(r.coords)[:, :2] - origin[:2] for r in _rings(ds.map_polygons(log_id, layer))]
            rec.log(
                f"world/map/{layer}",
                rr.LineStrips3D(rrd.ground_strips(rings), colors=[[110, 110, 110]], radii=0.05),
                static=True,
            )
        rec.log(
            "world/ego_path",
            rr.LineStrips3D([pose[:, :3] - origin], colors=[[160, 160, 160]], radii=0.08),
            static=True,
        )
        rec.log("world/ego/box", rrd.ego_box(EGO_LENGTH, EGO_WIDTH), static=True)
        rrd.log_camera(rec, "world/ego/camera", K, sensor2ego, w, h, static=True)
        asset = rr.AssetVideo(path=video)
        rec.log("world/ego/camera", asset, static=True)
        frame_ns = asset.read_frame_timestamps_nanos()
        if len(frame_ns) != len(rows):
            raise DawnDataError(video, f"{len(frame_ns)} video frames, the log has {len(rows)} frames")
        times = [rr.TimeColumn("frame", sequence=range(len(rows))), rr.TimeColumn("time", duration=t_s)]
        rec.send_columns(
            "world/ego/camera", indexes=times, columns=rr.VideoFrameReference.columns_nanos(frame_ns)
        )
        for k, f in enumerate(rows):
            rec.set_time("frame", sequence=k)
            rec.set_time("time", duration=float(t_s[k]))
            rec.log(
                "world/ego",
                rr.Transform3D(
                    translation=pose[k, :3] - origin, rotation_axis_angle=rrd.yaw_rotation(pose[k, 3])
                ),
            )
            ahead = pose[k + 1 : k + 1 + future]
            path = poses_in_frame(ahead[:, 0], ahead[:, 1], ahead[:, 3], *pose[k, [0, 1, 3]])
            rec.log(
                "world/ego/future",
                rr.LineStrips3D(
                    rrd.ground_strips([np.r_[[[0.0, 0.0, 0.0]], path]]), colors=[GROUND_TRUTH], radii=0.12
                ),
            )
            if f["agents"] is not None:
                rec.log("world/agents", rrd.agent_boxes(f["agents"], origin))
            if f["ego_vx"] is not None:
                rec.log("ego/speed", rr.Scalars(float(np.hypot(f["ego_vx"], f["ego_vy"] or 0.0))))
            if f["caption"]:
                rec.log("caption", rr.TextLog(f["caption"]))
    return Path(out)


def _map_layers(ds: Dataset, log_id: str) -> list[str]:
    import polars as pl

    path = ds.map_path(log_id)
    return (
        sorted(pl.read_parquet(path, columns=["layer"])["layer"].unique().to_list()) if path.exists() else []
    )


def _rings(polygons: list) -> list:
    """Every exterior and interior ring of (multi)polygons."""
    out = []
    for poly in polygons:
        for g in getattr(poly, "geoms", [poly]):
            out.append(g.exterior)
            out.extend(g.interiors)
    return out


def _preview_layout(captions: bool):
    """The viewer's default layout: the 3D world beside the camera (with paths, boxes and map drawn
    into it), the ego's speed and, where the log has them, its captions."""
    import rerun.blueprint as rrb

    from dawn_data import rrd

    side = [
        rrd.camera_view("/world/ego/camera", "/world/agents", "/world/ego/future", "/world/map/**"),
        rrb.TimeSeriesView(origin="/ego", name="ego"),
    ]
    if captions:
        side.append(rrb.TextLogView(origin="/caption", name="caption"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="world"), rrb.Vertical(*side), column_shares=[3, 2]
        ),
        collapse_panels=True,
    )
