"""In-memory records that sources yield and the converter writes.

A source turns its own on-disk format into these; everything downstream (resampling, resizing,
video encoding, Parquet) only ever sees these types. Units and frames follow schemas/frames.json:
global poses in metres / radians (yaw counter-clockwise from the global x axis), ego-frame
dynamics with x forward, y left. Fields a source lacks are None, never invented, and every value of
a frame is what was known at its timestamp: measured then, or derived from earlier samples only
(the provenance each source states in schemas/frames.json).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Agent:
    """One 3D box in the global frame at one frame's timestamp."""

    track_id: str
    category: str
    x: float
    y: float
    z: float  # box centre
    length: float
    width: float
    height: float
    yaw: float
    vx: float | None = None  # global frame, m/s
    vy: float | None = None


LIGHT_PHASES = ("green", "flashing", "amber", "red")  # TrafficLight.phase: a flashing green announces amber


@dataclass(frozen=True)
class TrafficLight:
    """One traffic light's state at a frame's timestamp, and where its stop line is (global frame)."""

    id: str  # the source's id of the light (NAVSIM: the lane connector it controls)
    red: bool  # NAVSIM's is_red: false is green or amber, which the source does not tell apart
    stop_x: float | None = None  # start of the controlled lane connector: the stop line, m
    stop_y: float | None = None
    phase: str | None = None  # green, flashing, amber or red where the source tells them apart


@dataclass(frozen=True)
class Camera:
    """A camera at the *source* resolution; the converter rescales intrinsics when it resizes."""

    name: str  # unified name, e.g. CAM_FRONT
    width: int
    height: int
    intrinsics: np.ndarray  # (3, 3) pinhole K in pixels
    sensor2ego: np.ndarray  # (4, 4) camera -> ego transform (camera axes: x right, y down, z forward)


@dataclass
class FrameRecord:
    """One source frame. `image` is a lazy loader so a log never holds all its pixels at once."""

    timestamp_us: int
    ego_x: float
    ego_y: float
    ego_z: float
    ego_yaw: float
    image: Callable[[], np.ndarray]  # () -> (H, W, 3) uint8 RGB at the camera's source resolution
    ego_vx: float | None = None
    ego_vy: float | None = None
    ego_ax: float | None = None
    ego_ay: float | None = None
    ego_yaw_rate: float | None = None
    driving_command: int | None = None  # 0 left, 1 straight, 2 right, 3 unknown
    agents: list[Agent] | None = None
    caption: str | None = None
    traffic_lights: list[TrafficLight] | None = None  # None when the source records no light states
    scenario: str | None = None  # scenario family in play (synthetic corpora), see schemas/frames.json
    source_token: str | None = None  # the source's own id for this frame (sample token, ...)
    image_path: str | None = None  # for error messages


@dataclass
class MapLayer:
    """Polygons of one layer (drivable_area, lane, ...) in the global frame, as WKB."""

    layer: str
    wkb: list[bytes]


@dataclass
class LogRecord:
    """One log / scene / clip of a source."""

    log_id: str
    source: str
    split: str  # train | val | test
    camera: Camera
    frames: Iterator[FrameRecord] | list[FrameRecord]  # in time order
    map_location: str | None = None
    vehicle: str | None = None
    date: str | None = None
    description: str | None = None
    source_path: str | None = None
    maps: list[MapLayer] = field(default_factory=list)
