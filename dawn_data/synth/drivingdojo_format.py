"""The procedural world written as a DrivingDojo release.

Layout (one folder per clip in each tree, as the released dataset ships it):

    meta.json                                      {CLIP: {"videos": [...], "action_info": [...]}}
    videos/CLIP/000000.jpg ...                     front-camera frames, numbered from 0
    action_info/CLIP/000000.txt ...                one file per frame transition k -> k+1: frames - 1
    camera_info_extrinsic_and_intrinsic/CLIP/camera.json

`meta.json` maps every clip to its two lists of paths relative to the corpus root; action file
k belongs to the transition from frame k to frame k + 1 (the official tools pair
`videos[:-1]` with `action_info`). An action file holds a single line `[dx dy dz]` without a
trailing newline (the official reader strips the first and last character of that line): the
position of the camera at frame k + 1 in the camera frame of frame k (x right, y down,
z forward), in metres. There is no rotation and no global pose.

Frames are sampled at a fixed 5 Hz. Neither the files nor the dataset card state the rate; the
official training recipes for DrivingDojo read consecutive frames (`--interval 1`) with
`--fps 5`, and 5 Hz is what this corpus uses. The rate is recorded nowhere in the files, so
readers take it as a parameter. Clip names follow the released pattern
`HHMMSS_VEHICLE_START_END` with START and END in unix seconds.

`camera.json` holds the pinhole intrinsic (3x3), the image size and the camera -> vehicle
extrinsic (4x4). The released dataset has this folder but does not document its files; this
corpus writes one JSON per clip. The vehicle frame has its origin at the centre of the rear
axle on the ground (x forward, y left, z up), the usual vehicle calibration frame.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dawn_data.geometry import rotate_from_ego, rotate_to_ego
from dawn_data.records import Camera
from dawn_data.staging import staged_folder
from dawn_data.synth import render
from dawn_data.synth.parallel import Progress, map_logs
from dawn_data.synth.world import EGO_REAR_AXLE, SUBSTEPS_HZ, SynthLog, simulate_log

FPS = 5.0
IMAGE_SIZE = (480, 270)  # W x H; a quarter of the fleet's 1920x1080, same aspect
HFOV_DEG = 120.0  # the fleet's front camera is a 120-degree one
JPEG_QUALITY = 90
VEHICLE = "synth"
CAMERA_DIR = "camera_info_extrinsic_and_intrinsic"
CAMERA_FILE = "camera.json"


def clip_name(sim: SynthLog, seconds: float) -> str:
    """`HHMMSS_VEHICLE_START_END` of a simulated log, START / END in unix seconds."""
    start = int(sim.t_us[0]) / 1e6
    clock = datetime.fromtimestamp(start, tz=timezone.utc).strftime("%H%M%S")
    return f"{clock}_{VEHICLE}{sim.seed}-{sim.index:03d}_{start:.1f}_{start + seconds:.1f}"


def format_action(t: Sequence[float]) -> str:
    """The one line of an action file: `[dx dy dz]` in metres, micrometre resolution."""
    dx, dy, dz = (float(v) for v in t)
    return f"[{dx:.6f} {dy:.6f} {dz:.6f}]"


def vehicle_extrinsic(camera: Camera) -> np.ndarray:
    """(4, 4) camera -> vehicle (rear-axle) transform of a camera mounted relative to the ego box centre."""
    t = np.array(camera.sensor2ego, dtype=np.float64)
    t[0, 3] += EGO_REAR_AXLE  # the box centre is EGO_REAR_AXLE ahead of the rear axle
    return t


def rear_axle_path(sim: SynthLog) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) rear-axle positions and (N,) headings of the continuous vehicle the world samples.

    The world integrates its bicycle model with forward Euler: between two integration steps the
    rear axle moves along the heading recorded at the first one, so the recorded heading is that
    of the path half an integration step later. A real vehicle's rear axle moves along its
    heading at every instant; the heading of that vehicle is the tangent of the path, i.e. the
    recorded one less yaw_rate * dt / 2. Relative motions are written for that vehicle (the
    difference to the recorded heading is a few milliradians at most), so that the files describe
    a physically consistent drive.
    """
    yaw = np.unwrap(sim.ego[:, 3])
    rear = sim.ego[:, :2] - np.stack(rotate_from_ego(EGO_REAR_AXLE, 0.0, yaw), -1)
    dt = 1.0 / (sim.hz * max(1, math.ceil(SUBSTEPS_HZ / sim.hz)))  # the world's integration step
    return rear, yaw - sim.ego[:, 8] * dt / 2


def camera_translations(rear: np.ndarray, heading: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """(N - 1, 3) position of the camera at frame k + 1 in the camera frame of frame k (flat ground).

    rear (N, 2) and heading (N,) are the vehicle poses in the global frame; extrinsic (4, 4) maps
    camera to vehicle coordinates.
    """
    lever = extrinsic[:3, 3]
    cam = rear + np.stack(rotate_from_ego(lever[0], lever[1], heading), -1)  # (N, 2) global
    d = np.diff(cam, axis=0)
    in_vehicle = np.stack([*rotate_to_ego(d[:, 0], d[:, 1], heading[:-1]), np.zeros(len(d))], -1)
    # (N - 1, 3) vehicle frame k
    return in_vehicle @ extrinsic[:3, :3]  # rows: R^T v, camera frame k


def camera_info(camera: Camera, extrinsic: np.ndarray) -> dict:
    return {
        "width": camera.width,
        "height": camera.height,
        "intrinsic": np.asarray(camera.intrinsics, dtype=np.float64).tolist(),
        "extrinsic": np.asarray(extrinsic, dtype=np.float64).tolist(),
    }


def write(
    out: Path,
    logs: int = 4,
    seconds: float = 20.0,
    seed: int = 0,
    *,
    scenarios: str = "",
    image_size: tuple[int, int] = IMAGE_SIZE,
    workers: int = 1,
    progress: Progress | None = None,
) -> None:
    """Write `logs` simulated clips of `seconds` each as a DrivingDojo release under `out`.

    The corpus is built in a temporary sibling folder and renamed into place, replacing any
    previous `out`, so a failure leaves nothing half-written behind.
    `scenarios`: the world's scenario families, e.g. 'light,pedestrian' or 'all' (none by default;
    dawn_data.synth.scenarios). `workers`: processes writing clips at once (the same files whatever
    the number); `progress(done, total)` is called as clips finish.
    """
    with staged_folder(Path(out)) as tmp:
        jobs = [(tmp, seed, index, seconds, image_size, scenarios) for index in range(logs)]
        meta = dict(map_logs(_write_clip, jobs, workers, progress))
        _write_bytes(tmp / "meta.json", json.dumps(meta, indent=2).encode())


def _write_clip(
    root: Path, seed: int, index: int, seconds: float, image_size: tuple[int, int], scenarios: str
) -> tuple[str, dict[str, list[str]]]:
    """One clip's frames, actions and camera file: (clip name, its meta.json entry)."""
    camera = render.front_camera(*image_size, hfov_deg=HFOV_DEG)
    extrinsic = vehicle_extrinsic(camera)
    sim = simulate_log(seed, index, seconds=seconds, hz=FPS, scenarios=scenarios)
    name = clip_name(sim, seconds)
    frames = [f"videos/{name}/{k:06d}.jpg" for k in range(sim.n)]
    actions = [f"action_info/{name}/{k:06d}.txt" for k in range(sim.n - 1)]
    for k, rel in enumerate(frames):
        _write_bytes(root / rel, render.jpeg(render.render(sim, k, camera), JPEG_QUALITY))
    rear, heading = rear_axle_path(sim)
    for rel, t in zip(actions, camera_translations(rear, heading, extrinsic)):
        _write_bytes(root / rel, format_action(t).encode())
    info = json.dumps(camera_info(camera, extrinsic), indent=2)
    _write_bytes(root / CAMERA_DIR / name / CAMERA_FILE, info.encode())
    return name, {"videos": frames, "action_info": actions}


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
