"""The privileged baseline: the ego-status MLP given the true scenario state at the anchor.

What only the image shows a camera-free planner (the light's phase, a pedestrian stepping out, a
car stopped in the lane, a parked car pulling out) is handed to this MLP as numbers, read from
what the unified dataset records at the anchor frame: its `traffic_lights` (state and stop line)
and its agents' boxes, categories and velocities, with the map's lanes to tell which boxes are on
the ego's path. Nothing after the anchor is used. The gap between the ego-status MLP and this one
is the information a planner can only get from the camera; per scenario family it says where.

Features (`SCENARIO_FEATURES`, distances in metres along the anchor's x axis, capped at RANGE_M
when nothing is there):

* light: a stop line ahead is recorded, it is red, flashing green or amber (the last two where the
  source records the phase: the synthetic corpus does, OpenScene does not), its distance, and how
  long it has shown that state, counted over the log's frames up to the anchor (`Scene.light_ages`,
  capped at PHASE_CAP_S): what a camera watching the light since then has seen, and what tells
  a flashing green that is about to turn amber from one that has just begun;
* pedestrian: the nearest pedestrian ahead on the ego's path (within PATH_HALF_WIDTH of its line) or
  walking into it, its distance, lateral offset and lateral velocity, and how many seconds pass,
  at their current velocities, until every such pedestrian is out of the path (the longest wait a
  yielding driver faces; CLEAR_CAP_S when one stands in it). A pedestrian who has crossed the path
  and walks away, or stands beside it, does not count: taking the nearest one near the road
  regardless told the MLP of walkers who no longer mattered and hid the one still crossing;
* stopped: the nearest vehicle standing (< 0.5 m/s) in the ego's lane, its distance.

That is the scenario state the benchmark asks for, and no more. The MLP was also given the lead
vehicle in the ego's lane, a vehicle pulling out of the shoulder and the nearest oncoming one;
trained on the demo's 30 logs those nine inputs let it fit its training windows in ways that do
not carry over (held-out L2@3s over all windows 1.38 m with them, 1.05 m without, the pedestrian
features as above and before the light's phase time), and without them it is the better planner on
each of the three corpora in the README's "Benchmarks".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
import torch

from dawn_data.anchor_frame import BOX_VX, BOX_VY, BOX_X, BOX_Y
from dawn_model.eval.baselines import EgoStatusMLP, ego_status_features
from dawn_model.eval.scenes import Scene, SceneBatch, stack_scenes

RANGE_M = 100.0  # farther than this ahead counts as nothing there
LANE_HALF_WIDTH = 1.9  # the ego lane's half width where the map has no lanes, m
PEDESTRIAN_ROOTS = ("human", "pedestrian")
PATH_HALF_WIDTH = LANE_HALF_WIDTH + 1.0  # a pedestrian this close to the ego's line is in its way, m
WALKING = 0.3  # m/s: a pedestrian moving slower across the road stands
PHASE_CAP_S = 15.0  # longer than any phase of the synthetic lights, s
CLEAR_CAP_S = 10.0  # the clear time of a pedestrian standing in the path, s
SCENARIO_FEATURES = (
    "light_present",
    "light_red",
    "light_flashing",
    "light_amber",
    "light_distance",
    "light_phase_time",
    "pedestrian_present",
    "pedestrian_distance",
    "pedestrian_lateral",
    "pedestrian_lateral_speed",
    "pedestrian_clear_time",
    "stopped_present",
    "stopped_distance",
)


# fixed scales of the features (mean 0): a situation rare or absent in training (a pedestrian in a
# small corpus) must not land hundreds of standard deviations out
FEATURE_SCALES = {
    "present": 1.0,
    "red": 1.0,
    "flashing": 1.0,
    "amber": 1.0,
    "distance": 25.0,
    "lateral": 5.0,
    "speed": 5.0,
    "time": 5.0,
}


def _scale(name: str) -> float:
    return next(v for k, v in FEATURE_SCALES.items() if name.endswith(k))


def _ego_lane(scene: Scene):
    """The lane polygon the ego stands in at the anchor (anchor frame), None without one."""
    origin = shapely.Point(0.0, 0.0)
    lanes = [g for g in scene.maps.get("lane", []) if g.contains(origin)]
    return min(lanes, key=lambda g: g.area) if lanes else None


def scenario_state(scene: Scene) -> np.ndarray:
    """(len(SCENARIO_FEATURES),) float32 features of one scene at its anchor (see module docstring)."""
    out = np.zeros(len(SCENARIO_FEATURES), dtype=np.float64)
    f = dict.fromkeys(SCENARIO_FEATURES, 0.0)
    for key in SCENARIO_FEATURES:
        if key.endswith("distance"):
            f[key] = RANGE_M
    lights = scene.lights
    ages = scene.light_ages if len(scene.light_ages) == len(lights) else np.zeros(len(lights))
    if len(lights):
        keep = np.isfinite(lights[:, 0])
        keep &= (lights[:, 0] > 0.0) & (lights[:, 0] < RANGE_M) & (np.abs(lights[:, 1]) < 10.0)
        lights, ages = lights[keep], ages[keep]
    if len(lights):
        i = int(np.argmin(lights[:, 0]))
        nearest = lights[i]
        f.update(
            light_present=1.0,
            light_red=float(nearest[2]),
            light_flashing=float(nearest[3]),
            light_amber=float(nearest[4]),
            light_distance=float(nearest[0]),
            light_phase_time=float(min(ages[i], PHASE_CAP_S)),
        )

    boxes = scene.agents[0]
    if len(boxes):
        b = boxes.box
        x, y = b[:, BOX_X], b[:, BOX_Y]
        vx, vy = np.nan_to_num(b[:, BOX_VX]), np.nan_to_num(b[:, BOX_VY])
        speed = np.hypot(vx, vy)
        cats = [str(c).lower() for c in boxes.category]
        walker = np.array([c.split(".")[0] in PEDESTRIAN_ROOTS for c in cats], dtype=bool)
        vehicle = np.array([c.startswith("vehicle") for c in cats], dtype=bool)
        front = (x > 0.0) & (x < RANGE_M)
        lane = _ego_lane(scene)
        if lane is not None:
            in_lane = shapely.contains_xy(lane, x, y)
        else:
            in_lane = np.abs(y) < LANE_HALF_WIDTH
        on_path = np.abs(y) < PATH_HALF_WIDTH
        # walking towards the ego's line from either side of the road
        entering = (np.abs(vy) > WALKING) & (y * vy < 0.0) & (np.abs(y) < 12.0)
        sel = walker & front & (on_path | entering)
        if sel.any():
            j = np.flatnonzero(sel)[np.argmin(x[sel])]
            y_sel, vy_sel = y[sel], vy[sel]
            # until the far edge of the path in the direction each walks
            clear = np.where(
                np.abs(vy_sel) > WALKING,
                (PATH_HALF_WIDTH - y_sel * np.sign(vy_sel)) / np.maximum(np.abs(vy_sel), WALKING),
                CLEAR_CAP_S,
            )
            f.update(
                pedestrian_present=1.0,
                pedestrian_distance=float(x[j]),
                pedestrian_lateral=float(y[j]),
                pedestrian_lateral_speed=float(vy[j]),
                pedestrian_clear_time=float(np.clip(clear.max(), 0.0, CLEAR_CAP_S)),
            )
        sel = vehicle & front & in_lane & (speed < 0.5)
        if sel.any():
            f.update(stopped_present=1.0, stopped_distance=float(np.min(x[sel])))
    out[:] = [f[k] for k in SCENARIO_FEATURES]
    return out.astype(np.float32)


def scenario_states(scenes: Sequence[Scene]) -> np.ndarray:
    """(B, len(SCENARIO_FEATURES)) features of many scenes."""
    return np.stack([scenario_state(s) for s in scenes]) if scenes else np.zeros((0, len(SCENARIO_FEATURES)))


class PrivilegedMLP(EgoStatusMLP):
    """The ego-status MLP with the scenario state of each scene appended to its inputs."""

    extra_inputs = len(SCENARIO_FEATURES)

    def _input_statistics(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(SCENARIO_FEATURES)
        mean, std = super()._input_statistics(x)
        mean[-n:] = 0.0
        std[-n:] = torch.tensor([_scale(k) for k in SCENARIO_FEATURES], dtype=std.dtype)
        return mean, std

    def _inputs(self, scenes: Sequence[Scene] | SceneBatch) -> tuple[SceneBatch, torch.Tensor]:
        if isinstance(scenes, SceneBatch):
            raise TypeError("the privileged MLP reads each scene's agents and lights: pass the scenes")
        batch = stack_scenes(scenes)
        if batch.history.shape[1] != self.history:
            raise ValueError(f"model expects {self.history} history frames, got {batch.history.shape[1]}")
        x = np.concatenate([ego_status_features(batch), scenario_states(scenes)], axis=1)
        return batch, torch.from_numpy(x)
