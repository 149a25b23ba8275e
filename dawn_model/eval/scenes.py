"""Evaluation scenes: what the metrics need about one window, in the anchor frame.

A `Scene` holds, for one window of the unified dataset, everything in the anchor frame's ego
coordinates (x forward, y left, metres; yaw counter-clockwise, radians): the recorded history and
future ego poses, the ego status at the anchor (velocity, acceleration, yaw rate, driving command),
the other agents' boxes at the anchor and every future frame (2 Hz, as recorded), the map layers
(drivable area, lanes, intersections) and the recorded route (the ego path from the window's first
frame to the end of its log, which the PDMS reference planner follows).

`agent_tracks` resamples a scene's boxes to 10 Hz by track id for the PDM score, the way NAVSIM's
metric cache interpolates its 2 Hz annotations. `stack_scenes` gathers the ego status of many
windows into arrays for the vectorised baselines and metrics.

The ego status is read as the converter wrote it, through `dawn_data.ego_status` (the code path
training and the NAVSIM agent adapter use too): nothing is filled in or re-derived here, and a
value the source lacks stays NaN. A missing command is 3 (unknown).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import polars as pl
import shapely

from dawn_data.anchor_frame import (
    BOX_LENGTH,
    BOX_VX,
    BOX_VY,
    BOX_WIDTH,
    BOX_X,
    BOX_Y,
    BOX_YAW,
    MAP_CLIP_M,
    MAP_LAYERS,
    boxes_in_frame,
    geoms_in_frame,
)
from dawn_data.commands import UNKNOWN
from dawn_data.dataset import Dataset, windows_filename
from dawn_data.ego_status import anchor_status
from dawn_data.errors import DawnDataError
from dawn_data.geometry import box_corners, poses_in_frame, to_ego_frame, wrap_angle

AGENT_RADIUS_M = 120.0  # boxes farther than this from the anchor at every frame cannot matter in 4-5 s
ROUTE_MIN_STEP_M = 0.5  # route vertices closer than this to the previous one are dropped (standstill)

# nuPlan's AGENT_TYPES (vehicle, pedestrian, bicycle), by the first word of the category name in
# nuScenes ("vehicle.car", "human.pedestrian.adult") and NAVSIM ("vehicle", "pedestrian", "bicycle").
# Everything else (barriers, cones, signs, generic objects) is a static object.
AGENT_CATEGORY_ROOTS = frozenset({"vehicle", "human", "pedestrian", "bicycle", "cyclist"})

FRAME_COLUMNS = [
    "log_id",
    "frame_index",
    "timestamp_us",
    "ego_x",
    "ego_y",
    "ego_yaw",
    "ego_vx",
    "ego_vy",
    "ego_ax",
    "ego_ay",
    "ego_yaw_rate",
    "driving_command",
    "agents",
]
# read where the dataset has them (scenario corpora; datasets written before they existed lack them)
OPTIONAL_FRAME_COLUMNS = ["scenario", "traffic_lights"]


def is_agent_category(category: str) -> bool:
    """True for road users (vehicles, pedestrians, cyclists), False for static objects."""
    root = category.lower().replace("_", ".").split(".")[0]
    return root in AGENT_CATEGORY_ROOTS


@dataclass
class Boxes:
    """Agents' boxes at one frame in the anchor frame."""

    track_id: np.ndarray  # (N,) object (str)
    category: np.ndarray  # (N,) object (str)
    box: np.ndarray  # (N, 7) float64: x, y, yaw, length, width, vx, vy (velocity NaN when unknown)

    def __len__(self) -> int:
        return len(self.track_id)

    @staticmethod
    def empty() -> Boxes:
        return Boxes(np.empty(0, dtype=object), np.empty(0, dtype=object), np.empty((0, 7)))

    def select(self, mask: np.ndarray) -> Boxes:
        return Boxes(self.track_id[mask], self.category[mask], self.box[mask])

    def agents_only(self) -> Boxes:
        """The road users (vehicles, pedestrians, cyclists) among the boxes."""
        return self.select(np.array([is_agent_category(c) for c in self.category], dtype=bool))


@dataclass
class Scene:
    """One window, everything in the anchor frame (see the module docstring)."""

    window_id: str
    log_id: str
    anchor_frame: int
    dt: float  # seconds between frames (0.5 at 2 Hz)
    history: np.ndarray  # (H, 3) recorded poses of the history frames; the last is (0, 0, 0)
    future: np.ndarray  # (F, 3) recorded poses of the window's future frames
    velocity: np.ndarray  # (2,) ego vx, vy (m/s) in the anchor frame; NaN where the source has none
    acceleration: np.ndarray  # (2,) ego ax, ay (m/s^2)
    yaw_rate: float  # rad/s
    command: int  # 0 left, 1 straight, 2 right, 3 unknown
    agents: list[Boxes]  # F + 1 entries: the anchor frame, then every future frame
    maps: dict[str, list]  # layer -> shapely polygons (anchor frame, clipped)
    route: np.ndarray  # (M, 3) recorded poses from the window's first frame to the end of the log
    speeds: np.ndarray  # (H + F,) recorded ego speed over the window's frames (m/s)
    family: str | None = None  # the anchor frame's scenario family (frames column `scenario`)
    # (L, 5) the traffic lights the anchor frame records: stop line x, y (anchor frame; NaN where
    # unknown), red (1.0) or not (0.0), and flashing green, amber (1.0 or 0.0; 0.0 where the source
    # records no phase, as OpenScene)
    lights: np.ndarray = field(default_factory=lambda: np.empty((0, 5)))
    # (L,) seconds each of those lights has shown its current state, as far back as the log's frames
    # up to the anchor go (0.0 at a log's first frame, or where the state just changed)
    light_ages: np.ndarray = field(default_factory=lambda: np.empty(0))

    def gt_trajectory(self, num_poses: int) -> np.ndarray:
        """The recorded future: (num_poses, 3) poses at dt steps."""
        if num_poses > len(self.future):
            raise ValueError(
                f"window {self.window_id} has {len(self.future)} future frames, {num_poses} asked"
            )
        return self.future[:num_poses]

    @property
    def drivable_area(self) -> list:
        return self.maps.get("drivable_area", [])


@dataclass
class SceneBatch:
    """Ego status and recorded poses of B windows, stacked for vectorised code."""

    window_id: list[str]
    history: np.ndarray  # (B, H, 3)
    future: np.ndarray  # (B, F, 3)
    velocity: np.ndarray  # (B, 2)
    acceleration: np.ndarray  # (B, 2)
    yaw_rate: np.ndarray  # (B,)
    command: np.ndarray  # (B,) int64

    def __len__(self) -> int:
        return len(self.window_id)


def stack_scenes(scenes: Sequence[Scene]) -> SceneBatch:
    """Scenes -> SceneBatch; all scenes must have the same number of history and future frames."""
    if not scenes:
        raise ValueError("no scenes to stack")
    shapes = {(s.history.shape, s.future.shape) for s in scenes}
    if len(shapes) != 1:
        raise ValueError(f"scenes differ in history/future length: {sorted(shapes)}")
    return SceneBatch(
        window_id=[s.window_id for s in scenes],
        history=np.stack([s.history for s in scenes]),
        future=np.stack([s.future for s in scenes]),
        velocity=np.stack([s.velocity for s in scenes]),
        acceleration=np.stack([s.acceleration for s in scenes]),
        yaw_rate=np.array([s.yaw_rate for s in scenes], dtype=np.float64),
        command=np.array([s.command for s in scenes], dtype=np.int64),
    )


# ---------------------------------------------------------------------------------------------
# Loading


def _float_column(frames: pl.DataFrame, name: str) -> np.ndarray:
    return frames[name].cast(pl.Float64).fill_null(np.nan).to_numpy()


def _route(ego: np.ndarray, first: int, anchor: int) -> np.ndarray:
    """Recorded ego poses from `first` to the end of the log in the anchor frame, standstills dropped."""
    ox, oy, oyaw = ego[anchor]
    poses = poses_in_frame(ego[first:, 0], ego[first:, 1], ego[first:, 2], ox, oy, oyaw)
    keep = [0]
    for i in range(1, len(poses)):
        if np.hypot(*(poses[i, :2] - poses[keep[-1], :2])) >= ROUTE_MIN_STEP_M:
            keep.append(i)
    return poses[keep]


def _lights_in_frame(lights: list | None, ox: float, oy: float, oyaw: float) -> np.ndarray:
    """A frame's traffic_lights structs -> (L, 5) stop line x, y in the pose's frame, red, flashing
    green and amber (Scene.lights)."""
    if not lights:
        return np.empty((0, 5))
    x = np.array([np.nan if v["stop_x"] is None else v["stop_x"] for v in lights], dtype=np.float64)
    y = np.array([np.nan if v["stop_y"] is None else v["stop_y"] for v in lights], dtype=np.float64)
    lx, ly = to_ego_frame(x, y, ox, oy, oyaw)
    red = [float(v["red"]) for v in lights]
    flashing = [float(v.get("phase") == "flashing") for v in lights]
    amber = [float(v.get("phase") == "amber") for v in lights]
    return np.stack([lx, ly, np.array(red), np.array(flashing), np.array(amber)], axis=1)


def _light_ages(lights: list | None, dt: float) -> list[dict[str, float]]:
    """Per frame: light id -> seconds it has shown its current state (red and phase), counted over
    that frame and the ones before it only."""
    out: list[dict[str, float]] = []
    last: dict[str, tuple] = {}  # light id -> (state, age) at the frame before
    for frame in lights or []:
        now = {}
        for v in frame or []:
            state = (bool(v["red"]), v.get("phase"))
            before = last.get(v["id"])
            now[v["id"]] = (state, before[1] + dt if before is not None and before[0] == state else 0.0)
        out.append({lid: age for lid, (_, age) in now.items()})
        last = now
    return out


def scenes_from_log(
    log_id: str,
    frames: pl.DataFrame,
    maps: dict[str, list],
    windows: pl.DataFrame,
    history: int,
    dt: float,
    agent_radius: float = AGENT_RADIUS_M,
) -> list[Scene]:
    """Scenes of one log's windows (rows of the window index) from its frames (sorted) and map."""
    if not np.array_equal(frames["frame_index"].to_numpy(), np.arange(frames.height)):
        raise DawnDataError(None, f"log {log_id}: frame_index is not 0, 1, 2, ... in the frames table")
    ego = np.stack([_float_column(frames, c) for c in ("ego_x", "ego_y", "ego_yaw")], axis=1)
    speed = np.hypot(_float_column(frames, "ego_vx"), _float_column(frames, "ego_vy"))
    rows = frames.select([c for c in frames.columns if c not in ("agents", "traffic_lights")]).to_dicts()
    lights = frames["traffic_lights"].to_list() if "traffic_lights" in frames.columns else None
    agents = frames["agents"].to_list()
    ages = _light_ages(lights, dt)
    scenes = []
    for w in windows.iter_rows(named=True):
        a, first, last = int(w["anchor_frame"]), int(w["first_frame"]), int(w["last_frame"])
        if last >= len(ego) or first < 0 or a - first + 1 != history:
            raise DawnDataError(
                None, f"window {w['window_id']} does not fit log {log_id} ({len(ego)} frames)"
            )
        ox, oy, oyaw = ego[a]
        hist = poses_in_frame(
            ego[first : a + 1, 0], ego[first : a + 1, 1], ego[first : a + 1, 2], ox, oy, oyaw
        )
        fut = poses_in_frame(
            ego[a + 1 : last + 1, 0], ego[a + 1 : last + 1, 1], ego[a + 1 : last + 1, 2], ox, oy, oyaw
        )
        vel, acc, yaw_rate = anchor_status(rows[a])
        window_speed = speed[first : last + 1].copy()
        if np.isnan(window_speed).any():  # fall back on pose differences where the source has no velocity
            moved = np.hypot(*np.diff(ego[first : last + 1, :2], axis=0).T) / dt
            fallback = np.concatenate([moved[:1], moved])
            window_speed = np.where(np.isnan(window_speed), fallback, window_speed)
        command = rows[a]["driving_command"]
        scenes.append(
            Scene(
                window_id=w["window_id"],
                log_id=log_id,
                anchor_frame=a,
                dt=dt,
                history=hist,
                future=fut,
                velocity=vel,
                acceleration=acc,
                yaw_rate=yaw_rate,
                command=UNKNOWN if command is None else int(command),
                agents=[
                    Boxes(*boxes_in_frame(agents[k], ox, oy, oyaw, agent_radius)) for k in range(a, last + 1)
                ],
                maps={layer: geoms_in_frame(g, ox, oy, oyaw, MAP_CLIP_M) for layer, g in maps.items()},
                route=_route(ego, first, a),
                speeds=window_speed,
                family=rows[a].get("scenario"),
                lights=_lights_in_frame(lights[a] if lights is not None else None, ox, oy, oyaw),
                light_ages=np.array([ages[a][v["id"]] for v in (lights[a] or [])] if lights else [], float),
            )
        )
    return scenes


def load_scenes(
    dataset: Dataset,
    split: str | Sequence[str] | None = None,
    window_ids: Sequence[str] | None = None,
    history: int = 4,
    future: int = 12,
    stride: int = 1,
    agent_radius: float = AGENT_RADIUS_M,
    windows: pl.DataFrame | None = None,
) -> list[Scene]:
    """Scenes of a dataset's windows (index hH-fF-sS), optionally restricted to splits or ids.

    Windows are returned in index order (log, anchor). `windows`: rows with the index's columns to
    use instead of the index (e.g. windows whose future ends with the log, which it leaves out).
    """
    index_path = dataset.root / "index" / windows_filename(history, future, stride)
    windows = dataset.windows(history, future, stride) if windows is None else windows
    if split is not None:
        splits = [split] if isinstance(split, str) else list(split)
        windows = windows.filter(pl.col("split").is_in(splits))
    if window_ids is not None:
        wanted = list(window_ids)
        windows = windows.filter(pl.col("window_id").is_in(wanted))
        missing = sorted(set(wanted) - set(windows["window_id"].to_list()))
        if missing:
            raise DawnDataError(
                index_path, f"unknown windows {missing[:3]}{'...' if len(missing) > 3 else ''}"
            )
    if abs(dataset.fps - 2.0) > 1e-6:
        raise DawnDataError(
            dataset.root / "meta" / "info.json", f"evaluation needs 2 Hz frames, got {dataset.fps}"
        )
    dt = 1.0 / dataset.fps
    logs = windows["log_id"].unique(maintain_order=True).to_list()
    if not logs:
        return []
    scan = dataset.scan_frames()
    present = set(scan.collect_schema().names())
    frames = (
        scan.filter(pl.col("log_id").is_in(logs))
        .select(FRAME_COLUMNS + [c for c in OPTIONAL_FRAME_COLUMNS if c in present])
        .collect()
        .sort("log_id", "frame_index")
    )
    by_log = {key[0]: part for key, part in frames.group_by("log_id", maintain_order=True)}
    scenes: list[Scene] = []
    for log_id in logs:
        maps = {layer: dataset.map_polygons(log_id, layer) for layer in MAP_LAYERS}
        log_windows = windows.filter(pl.col("log_id") == log_id).sort("anchor_frame")
        scenes += scenes_from_log(log_id, by_log[log_id], maps, log_windows, history, dt, agent_radius)
    order = {wid: i for i, wid in enumerate(windows["window_id"].to_list())}
    return sorted(scenes, key=lambda s: order[s.window_id])


# ---------------------------------------------------------------------------------------------
# 10 Hz agent tracks (PDMS)


@dataclass
class AgentTracks:
    """Agents resampled to a fine time grid by track id (anchor frame)."""

    times: np.ndarray  # (T,) seconds after the anchor
    track_id: list[str]  # (A,)
    is_agent: np.ndarray  # (A,) bool: road user (True) or static object
    present: np.ndarray  # (T, A) bool
    state: np.ndarray  # (T, A, 5) x, y, yaw, vx, vy (zeros where absent; static objects have zero velocity)
    size: np.ndarray  # (A, 2) length, width of the first observation
    first_speed: np.ndarray  # (A,) speed at the first observation (nuPlan judges "stopped" on it)

    @property
    def num_agents(self) -> int:
        return len(self.track_id)

    def corners(self) -> np.ndarray:
        """(T, A, 4, 2) box corners: front-left, rear-left, rear-right, front-right."""
        return box_corners(
            self.state[..., 0], self.state[..., 1], self.state[..., 2], self.size[:, 0], self.size[:, 1]
        )

    def polygons(self) -> np.ndarray:
        """(T, A) shapely polygons, None where the agent is absent."""
        polys = shapely.polygons(self.corners())
        return np.where(self.present, polys, None)


def agent_tracks(scene: Scene, horizon_s: float = 5.0, step_s: float = 0.1) -> AgentTracks:
    """The scene's boxes at `step_s` over [0, horizon_s], interpolated by track id.

    Each track's x, y, unwrapped yaw and velocity are interpolated linearly between the frames it
    is annotated in and it is absent outside that span; a track annotated in a single frame is
    kept in place over the whole horizon (NAVSIM's metric cache does the same). Velocities a source
    lacks are differentiated from the track's positions. The horizon is cut to the frames the
    window has.
    """
    num_frames = min(len(scene.agents), int(round(horizon_s / scene.dt)) + 1)
    frame_t = np.arange(num_frames) * scene.dt
    times = np.arange(int(round(frame_t[-1] / step_s)) + 1) * step_s
    obs: dict[str, list[tuple[float, np.ndarray, str]]] = {}
    for k in range(num_frames):
        boxes = scene.agents[k]
        for tid, cat, box in zip(boxes.track_id, boxes.category, boxes.box):
            obs.setdefault(str(tid), []).append((frame_t[k], box, str(cat)))
    ids = list(obs)
    A, T = len(ids), len(times)
    present = np.zeros((T, A), dtype=bool)
    state = np.zeros((T, A, 5))
    size = np.zeros((A, 2))
    first_speed = np.zeros(A)
    is_agent = np.zeros(A, dtype=bool)
    for j, tid in enumerate(ids):
        t = np.array([o[0] for o in obs[tid]])
        b = np.stack([o[1] for o in obs[tid]])  # (n, 7)
        is_agent[j] = is_agent_category(obs[tid][0][2])
        size[j] = b[0, [BOX_LENGTH, BOX_WIDTH]]
        vel = b[:, [BOX_VX, BOX_VY]]
        if np.isnan(vel).any() and len(t) > 1:  # a source without box velocities: differentiate the track
            vel = np.where(np.isnan(vel), np.gradient(b[:, [BOX_X, BOX_Y]], t, axis=0), vel)
        vel = np.nan_to_num(vel) if is_agent[j] else np.zeros((len(b), 2))
        first_speed[j] = np.hypot(*vel[0])
        values = np.column_stack([b[:, BOX_X], b[:, BOX_Y], np.unwrap(b[:, BOX_YAW]), vel])  # (n, 5)
        if len(t) == 1:
            present[:, j] = True
            state[:, j] = values[0]
            continue
        inside = (times >= t[0] - 1e-9) & (times <= t[-1] + 1e-9)
        present[inside, j] = True
        for c in range(5):
            state[inside, j, c] = np.interp(times[inside], t, values[:, c])
    state[..., 2] = wrap_angle(state[..., 2])
    return AgentTracks(times, ids, is_agent, present, state, size, first_speed)
