"""Writing Rerun recordings (.rrd): the parts `dawn-data preview --rrd` and `dawn-model visualize --rrd`
share.

Conventions of every recording: `world` is right-handed with z up (the map frame of a log, or the
ego frame of an anchor: x forward, y left); a camera entity carries its extrinsics as a transform from
its parent and its intrinsics as a pinhole with the camera looking along +z (x right, y down), so the
viewer draws the 3D paths and boxes into the camera image as well. Headings become rotations about z.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

EGO_HEIGHT = 1.6  # m, for the drawn ego box


def require_rerun():
    try:
        import rerun as rr
    except ImportError as e:
        raise ValueError(
            "writing a Rerun recording needs rerun-sdk: pip install 'dawn-toolkit[rerun]'"
        ) from e
    return rr


@contextmanager
def recording(path: str | Path, application_id: str, recording_id: str, blueprint=None) -> Iterator:
    """A RecordingStream saving to `path` (with `blueprint` as the viewer's default layout); the file
    appears only when the block completes.

    Wall-clock and log-tick timelines are left out, so a recording depends only on what is logged.
    """
    rr = require_rerun()
    path = Path(path)
    if path.suffix.lower() != ".rrd":
        raise ValueError(f"{path}: a Rerun recording must end in .rrd")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.save(tmp, default_blueprint=blueprint)
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        yield rec
        rec.flush()
        rec.disconnect()  # writes the footer
        os.replace(tmp, path)
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise


def camera_view(camera: str, *overlays: str):
    """A 2D view of a camera entity with 3D entities drawn into it (through its pinhole)."""
    import rerun.blueprint as rrb

    return rrb.Spatial2DView(origin=camera, contents=["$origin/**", *overlays], name="camera")


def yaw_rotation(yaw: float):
    rr = require_rerun()
    return rr.RotationAxisAngle(axis=(0.0, 0.0, 1.0), radians=float(yaw))


def log_camera(
    rec, entity: str, K: np.ndarray, sensor2ego: np.ndarray, width: int, height: int, static: bool
) -> None:
    """Camera extrinsics (camera -> parent) and pinhole intrinsics at `entity`."""
    rr = require_rerun()
    rec.log(entity, rr.Transform3D(translation=sensor2ego[:3, 3], mat3x3=sensor2ego[:3, :3]), static=static)
    rec.log(
        entity,
        rr.Pinhole(image_from_camera=K, resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF),
        static=static,
    )


def ego_box(length: float, width: float):
    """The ego vehicle as a box around its reference point (the origin of its frame), on the ground."""
    rr = require_rerun()
    return rr.Boxes3D(
        centers=[[0.0, 0.0, EGO_HEIGHT / 2]],
        half_sizes=[[length / 2, width / 2, EGO_HEIGHT / 2]],
        colors=[[240, 240, 240]],
        labels=["ego"],
    )


def agent_boxes(agents: list[dict], origin: np.ndarray):
    """Boxes3D of agent dicts (schema fields, global frame) less `origin`. Colours follow track ids, so
    one road user keeps its colour over time."""
    rr = require_rerun()
    xyz = np.array([[a["x"], a["y"], a["z"]] for a in agents], dtype=np.float64).reshape(-1, 3) - origin
    return rr.Boxes3D(
        centers=xyz,
        half_sizes=[[a["length"] / 2, a["width"] / 2, a["height"] / 2] for a in agents],
        rotation_axis_angles=[yaw_rotation(a["yaw"]) for a in agents],
        colors=[track_colour(a["track_id"]) for a in agents],
        labels=[a["category"] for a in agents],
        show_labels=False,
    )


def track_colour(track_id: str) -> list[int]:
    """A stable, fairly bright colour for a track id."""
    h = 0
    for ch in str(track_id):
        h = (h * 131 + ord(ch)) % 2**32
    rng = np.random.default_rng(h)
    return (rng.integers(60, 256, 3)).tolist()


def ground_strips(rings: list[np.ndarray], z: float = 0.0) -> list[np.ndarray]:
    """(K, 2) rings or paths -> (K, 3) strips at height z."""
    return [np.c_[np.asarray(r, dtype=np.float64)[:, :2], np.full(len(r), z)] for r in rings]
