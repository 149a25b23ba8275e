"""PDMS (re-implementation): NAVSIM v1's PDM score on the unified schema, without the simulator.

    PDMS = NC * DAC * (5 * TTC + 5 * EP + 2 * C) / 12

computed per window and averaged over windows (reported in percent). The rules follow NAVSIM v1's
`PDMScorer` (navsim/planning/simulation/planner/pdm_planner/scoring) and nuPlan's metrics:

* Trajectory: the 8 planned poses (0.5 s apart, rear axle, anchor frame) are prefixed with the
  anchor pose and interpolated linearly to 10 Hz over 4 s (41 states). Velocities come from
  central differences of the interpolated positions (the first state keeps the recorded velocity
  and acceleration), longitudinal acceleration from differences of the longitudinal velocity.
* Ego footprint: the Chrysler Pacifica of nuPlan (5.176 m x 2.297 m, centre 1.461 m ahead of the
  rear axle), as shapely polygons with corners front-left, rear-left, rear-right, front-right.
* NC (no at-fault collision): at every state, each box the footprint intersects (once per track)
  is classified as nuPlan does: ego stopped (speed <= 0.05 m/s) -> not at fault; the other
  stopped (a static object, or a road user whose first annotated speed is <= 0.05 m/s) -> at
  fault; the other behind the ego (more than 150 deg off its heading, seen from the rear axle) ->
  not at fault (being rear-ended); the ego's front edge touches it -> at fault; otherwise a lateral
  contact, at fault only while the ego is in several lanes at once or off the drivable area. An
  at-fault collision with a road user gives 0, with a static object 0.5. Tracks hit without fault
  are ignored afterwards.
* DAC: 0 if at any state a footprint corner lies outside the drivable area, else 1.
* TTC: at every state (ego faster than 5e-3 m/s) the footprint is projected along the current
  heading at the current speed 0, 0.3, 0.6 and 0.9 s ahead and checked against the boxes at those
  times; an intersected box ahead (within 30 deg of the heading), or one not behind while the ego
  is in several lanes / off-road / in an intersection, gives 0.
* EP: progress of the footprint centre along the route from the first to the last state,
  clipped at 0, times NC * DAC, divided by the same quantity of the reference planner
  (`reference_planner`, the best of its IDM proposals by this very score), capped at 1; if
  neither makes more than 5 m of progress, EP is 1 (0 when NC * DAC is 0).
* C (comfort): all of NAVSIM's six bounds hold at every state, with its Savitzky-Golay smoothing
  (windows and orders as in `pdm_comfort_metrics.py`): longitudinal acceleration in
  (-4.05, 2.40) m/s^2, |lateral acceleration| < 4.89 m/s^2, |jerk| < 8.37 m/s^3, |longitudinal
  jerk| < 4.13 m/s^3, |yaw acceleration| < 1.93 rad/s^2, |yaw rate| < 0.95 rad/s.

Where this differs from the official, simulator-based score:

1. No simulation: NAVSIM tracks the interpolated trajectory with an LQR controller and propagates a
   kinematic bicycle model before scoring; here the interpolated poses are scored as they are,
   with finite-difference dynamics. Jerky or physically infeasible trajectories therefore score
   differently (the simulator smooths them, and its lag moves the footprint).
2. Lateral acceleration: the official bicycle state carries zero lateral acceleration, so that bound
   never fails there; here it is speed x yaw rate (`PDMSConfig.lateral_acceleration=False`
   restores the official behaviour).
3. Map: the drivable area, lane and intersection polygons of the unified map layers replace
   nuPlan's map API (roadblocks, lanes, lane connectors); without a `lane` layer the "several
   lanes" condition is never true. Red lights are not modelled.
4. Reference for EP: IDM along the recorded route instead of PDM-Closed along the lane graph,
   speed limit from the recorded speeds, oracle future boxes (see `reference_planner`).
5. Agents: the window's annotated boxes at 2 Hz interpolated to 10 Hz by track id (as NAVSIM's
   metric cache does), over the frames the window has; beyond its last frame the last boxes
   are held.
6. Driving-direction compliance (weight 0 in v1) and NAVSIM v2's extended metrics are not computed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from math import factorial

import numpy as np
import shapely
from numpy.lib.stride_tricks import sliding_window_view
from shapely.geometry import LineString

from dawn_data.errors import DawnDataError
from dawn_data.geometry import box_corners, from_ego_frame, rotate_to_ego
from dawn_model.eval.reference_planner import IDMConfig, hermite_path, idm_proposals
from dawn_model.eval.scenes import AgentTracks, Scene, agent_tracks

METRICS = ("NC", "DAC", "EP", "TTC", "C", "PDMS")

# Ego state layout of the (K, T, 7) arrays
S_X, S_Y, S_YAW, S_VX, S_VY, S_AX, S_AY = range(7)
# Footprint coordinate layout of the (K, T, 5, 2) arrays (NAVSIM's BBCoordsIndex)
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)


@dataclass(frozen=True)
class VehicleParameters:
    """nuPlan's ego vehicle (Chrysler Pacifica)."""

    length: float = 5.176
    width: float = 2.297
    rear_axle_to_center: float = 1.461


@dataclass(frozen=True)
class ComfortBounds:
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_accel: float = 1.93
    max_abs_yaw_rate: float = 0.95


@dataclass(frozen=True)
class PDMSConfig:
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    horizon_s: float = 4.0
    step_s: float = 0.1
    pose_dt: float = 0.5
    observation_horizon_s: float = 5.0  # boxes are needed 0.9 s past the 4 s horizon for TTC
    ttc_offsets: tuple[int, ...] = (0, 3, 6, 9)  # 10 Hz steps of the TTC projection (0 ... 0.9 s)
    ttc_stopped_speed: float = 5e-3  # m/s: a slower ego never violates TTC
    collision_stopped_speed: float = 5e-2  # m/s: nuPlan's "stopped" for ego and tracks
    progress_distance_threshold: float = 5.0  # m
    ahead_angle_deg: float = 30.0
    behind_angle_deg: float = 150.0
    static_collision_score: float = 0.5
    lateral_acceleration: bool = True
    vehicle: VehicleParameters = field(default_factory=VehicleParameters)
    comfort: ComfortBounds = field(default_factory=ComfortBounds)
    reference: IDMConfig = field(default_factory=IDMConfig)

    @property
    def num_steps(self) -> int:
        return int(round(self.horizon_s / self.step_s))


# ---------------------------------------------------------------------------------------------
# Trajectory -> ego states


def dense_poses(
    poses: np.ndarray, pose_dt: float = 0.5, step_s: float = 0.1, horizon_s: float = 4.0
) -> np.ndarray:
    """(K, P, 3) planned poses at pose_dt (anchor excluded) -> (K, T, 3) at step_s from the anchor.

    Linear in x, y and the unwrapped yaw, like nuPlan's InterpolatedTrajectory.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"expected (K, P, 3) poses, got {poses.shape}")
    if poses.shape[1] * pose_dt < horizon_s - 1e-9:
        raise ValueError(f"{poses.shape[1]} poses at {pose_dt} s do not cover {horizon_s} s")
    full = np.concatenate([np.zeros((len(poses), 1, 3)), poses], axis=1)
    full[..., 2] = np.unwrap(full[..., 2], axis=1)
    t_src = np.arange(full.shape[1]) * pose_dt
    t_dst = np.arange(int(round(horizon_s / step_s)) + 1) * step_s
    out = np.empty((len(poses), len(t_dst), 3))
    for k in range(len(poses)):
        for c in range(3):
            out[k, :, c] = np.interp(t_dst, t_src, full[k, :, c])
    return out


def ego_states(
    poses: np.ndarray,
    velocity0: np.ndarray,
    acceleration0: np.ndarray,
    step_s: float = 0.1,
    lateral_acceleration: bool = True,
) -> np.ndarray:
    """(K, T, 3) dense rear-axle poses -> (K, T, 7) states x, y, yaw, vx, vy, ax, ay (body frame).

    The first state carries the recorded velocity and acceleration (the vehicle's actual state, as
    the ego status gives it; a value the source lacks counts as zero); later ones come from finite
    differences of the poses. Lateral acceleration is speed x yaw
    rate, or zero when `lateral_acceleration` is False (as in NAVSIM's bicycle model).
    """
    K, T, _ = poses.shape
    yaw = np.unwrap(poses[..., 2], axis=1)
    velocity0, acceleration0 = np.nan_to_num(velocity0), np.nan_to_num(acceleration0)
    # the planned trajectory is differentiated as a whole: it is an output, not an input
    v_world = np.gradient(poses[..., :2], step_s, axis=1)  # (K, T, 2)
    vx, vy = rotate_to_ego(v_world[..., 0], v_world[..., 1], yaw)
    vx[:, 0], vy[:, 0] = velocity0[0], velocity0[1]
    ax = np.gradient(vx, step_s, axis=1)
    ax[:, 0] = acceleration0[0]
    if lateral_acceleration:
        ay = vx * np.gradient(yaw, step_s, axis=1)
        ay[:, 0] = acceleration0[1]
    else:
        ay = np.zeros_like(ax)
    states = np.zeros((K, T, 7))
    states[..., S_X], states[..., S_Y], states[..., S_YAW] = poses[..., 0], poses[..., 1], poses[..., 2]
    states[..., S_VX], states[..., S_VY], states[..., S_AX], states[..., S_AY] = vx, vy, ax, ay
    return states


def footprint_coords(states: np.ndarray, vehicle: VehicleParameters) -> np.ndarray:
    """(K, T, 7) states -> (K, T, 5, 2): corners FL, RL, RR, FR and the centre."""
    yaw = states[..., S_YAW]
    cx, cy = from_ego_frame(vehicle.rear_axle_to_center, 0.0, states[..., S_X], states[..., S_Y], yaw)
    corners = box_corners(cx, cy, yaw, vehicle.length, vehicle.width)
    return np.concatenate([corners, np.stack([cx, cy], axis=-1)[..., None, :]], axis=-2)


# ---------------------------------------------------------------------------------------------
# Comfort


def savgol(y: np.ndarray, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """Savitzky-Golay filter along the last axis, equal to scipy.signal.savgol_filter(mode="interp").

    Inside, each output is the least-squares polynomial of the window around it (for an even
    window, the window starting window//2 - 1 samples before); the first and last window//2
    outputs come from the polynomial fitted to the first / last `window` samples.
    """
    y = np.asarray(y, dtype=np.float64)
    n = y.shape[-1]
    if window > n:
        raise ValueError(f"window {window} is longer than the signal ({n})")
    if polyorder >= window:
        raise ValueError(f"polyorder {polyorder} must be smaller than the window {window}")
    half = window // 2
    lead = half - 1 if window % 2 == 0 else half
    t = np.arange(window) - (window - 1) / 2
    coeffs = (
        np.linalg.pinv(np.vander(t, polyorder + 1, increasing=True))[deriv] * factorial(deriv) / delta**deriv
    )
    out = np.zeros_like(y)
    padded = np.concatenate(
        [np.zeros((*y.shape[:-1], lead)), y, np.zeros((*y.shape[:-1], window - 1 - lead))], axis=-1
    )
    out[...] = sliding_window_view(padded, window, axis=-1) @ coeffs
    # Edges: evaluate the polynomial fitted to the first / last `window` samples.
    fit = np.linalg.pinv(np.vander(np.arange(window, dtype=np.float64), polyorder + 1, increasing=True))
    powers = np.arange(polyorder + 1)
    scale = np.array([factorial(k) / factorial(k - deriv) if k >= deriv else 0.0 for k in powers])

    def evaluate(samples: np.ndarray, positions: np.ndarray) -> np.ndarray:
        c = samples @ fit.T  # (..., polyorder + 1)
        basis = scale * positions[:, None] ** np.maximum(powers - deriv, 0)  # (P, polyorder + 1)
        return (c @ basis.T) / delta**deriv

    out[..., :half] = evaluate(y[..., :window], np.arange(half, dtype=np.float64))
    out[..., n - half :] = evaluate(y[..., n - window :], np.arange(window - half, window, dtype=np.float64))
    return out


def comfort_signals(states: np.ndarray, step_s: float) -> dict[str, np.ndarray]:
    """The six smoothed signals NAVSIM bounds, each (K, T), rounded to 8 decimals as it does."""
    T = states.shape[1]
    ax, ay = states[..., S_AX], states[..., S_AY]
    heading = np.unwrap(states[..., S_YAW], axis=1)

    def accel(a: np.ndarray, window: int) -> np.ndarray:
        return np.round(savgol(a, min(window, T), 2), 8)

    def derivative(v: np.ndarray, window: int, order: int, polyorder: int) -> np.ndarray:
        return np.round(savgol(v, min(window, T), polyorder, deriv=order, delta=step_s), 8)

    # Windows as in pdm_comfort_metrics.py: accelerations over the whole horizon, jerk as the
    # whole-horizon derivative of an 8-sample smoothed acceleration, yaw rate / acceleration over
    # 5 samples (its yaw helpers never pass their window argument on).
    return {
        "lon_accel": accel(ax, T),
        "lat_accel": accel(ay, T),
        "jerk": derivative(accel(np.hypot(ax, ay), 8), T, 1, 2),
        "lon_jerk": derivative(accel(ax, 8), T, 1, 2),
        "yaw_accel": derivative(heading, 5, 2, 3),
        "yaw_rate": derivative(heading, 5, 1, 2),
    }


def comfort_checks(
    states: np.ndarray, step_s: float, bounds: ComfortBounds = ComfortBounds()
) -> dict[str, np.ndarray]:
    """Each bound's verdict per trajectory, (K,) bool (strict inequalities, as NAVSIM)."""
    sig = comfort_signals(states, step_s)

    def within(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
        return ((v > lo) & (v < hi)).all(axis=-1)

    return {
        "lon_accel": within(sig["lon_accel"], bounds.min_lon_accel, bounds.max_lon_accel),
        "lat_accel": within(sig["lat_accel"], -bounds.max_abs_lat_accel, bounds.max_abs_lat_accel),
        "jerk": within(sig["jerk"], -bounds.max_abs_jerk, bounds.max_abs_jerk),
        "lon_jerk": within(sig["lon_jerk"], -bounds.max_abs_lon_jerk, bounds.max_abs_lon_jerk),
        "yaw_accel": within(sig["yaw_accel"], -bounds.max_abs_yaw_accel, bounds.max_abs_yaw_accel),
        "yaw_rate": within(sig["yaw_rate"], -bounds.max_abs_yaw_rate, bounds.max_abs_yaw_rate),
    }


# ---------------------------------------------------------------------------------------------
# Scene inputs


@dataclass
class PDMSInputs:
    """What the scorer needs about one window, prepared once for every trajectory scored on it."""

    scene: Scene
    tracks: AgentTracks
    polygons: np.ndarray  # (T_obs, A) shapely polygons or None
    drivable: object  # prepared union of the drivable-area polygons
    lanes: list  # prepared lane polygons
    intersection: object | None  # prepared union of the intersection polygons
    route: LineString


def prepare_inputs(scene: Scene, config: PDMSConfig = PDMSConfig()) -> PDMSInputs:
    if not scene.drivable_area:
        raise DawnDataError(
            f"maps/{scene.log_id}.parquet", "no drivable_area polygons near the window; PDMS needs the map"
        )
    tracks = agent_tracks(scene, config.observation_horizon_s, config.step_s)
    drivable = shapely.union_all(scene.drivable_area)
    shapely.prepare(drivable)
    lanes = list(scene.maps.get("lane", []))
    for lane in lanes:
        shapely.prepare(lane)
    inter = scene.maps.get("intersection", [])
    intersection = shapely.union_all(inter) if inter else None
    if intersection is not None:
        shapely.prepare(intersection)
    route = LineString(hermite_path(scene.route, config.reference.extension_m))
    return PDMSInputs(scene, tracks, tracks.polygons(), drivable, lanes, intersection, route)


# ---------------------------------------------------------------------------------------------
# Scoring


@dataclass
class SubScores:
    """Per-trajectory sub-scores before EP normalisation, (K,) each."""

    nc: np.ndarray
    dac: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    progress: np.ndarray  # raw progress along the route (m)
    collision_step: np.ndarray  # first 10 Hz step of an at-fault collision (inf if none)
    ttc_step: np.ndarray

    @property
    def multiplier(self) -> np.ndarray:
        return self.nc * self.dac


def _relative_angle(ego_pose: np.ndarray, point: np.ndarray) -> float:
    """Angle between the ego heading and the direction from the rear axle to `point` (rad)."""
    d = point - ego_pose[:2]
    norm = np.hypot(*d)
    if norm < 1e-9:
        return 0.0
    cos = (np.cos(ego_pose[2]) * d[0] + np.sin(ego_pose[2]) * d[1]) / norm
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _ego_areas(coords: np.ndarray, inputs: PDMSInputs) -> tuple[np.ndarray, np.ndarray]:
    """(K, T) bool: in several lanes at once; a corner outside the drivable area."""
    x, y = coords[..., :4, 0], coords[..., :4, 1]  # (K, T, 4)
    off_road = ~shapely.contains_xy(inputs.drivable, x, y).all(axis=-1)
    if not inputs.lanes:
        return np.zeros(off_road.shape, dtype=bool), off_road
    in_lane = np.stack([shapely.contains_xy(lane, x, y) for lane in inputs.lanes], axis=-2)  # (K, T, L, 4)
    touched = in_lane.any(axis=-1).sum(axis=-1) > 1
    none_whole = (in_lane.sum(axis=-1) != 4).all(axis=-1)
    return touched & none_whole, off_road


@dataclass
class _Footprints:
    """Footprint geometry and area flags of K trajectories, shared by the sub-scores."""

    states: np.ndarray  # (K, T, 7)
    coords: np.ndarray  # (K, T, 5, 2)
    polygons: np.ndarray  # (K, T)
    speed: np.ndarray  # (K, T)
    multiple_lanes: np.ndarray  # (K, T) bool
    off_road: np.ndarray  # (K, T) bool


def _no_at_fault_collision(
    fp: _Footprints, inputs: PDMSInputs, config: PDMSConfig
) -> tuple[np.ndarray, np.ndarray]:
    """NC (K,) and the first at-fault collision step (K,), nuPlan's collision classification."""
    tracks, agent_polys = inputs.tracks, inputs.polygons
    K, T = fp.speed.shape
    behind = np.deg2rad(config.behind_angle_deg)
    nc, first = np.ones(K), np.full(K, np.inf)
    ignored: list[set[int]] = [set() for _ in range(K)]  # tracks hit without fault
    for t in range(T):
        obs = min(t, len(agent_polys) - 1)
        hits = shapely.intersects(fp.polygons[:, t, None], agent_polys[obs][None, :])  # (K, A)
        for k, a in zip(*np.nonzero(hits)):
            if a in ignored[k]:
                continue
            if fp.speed[k, t] <= config.collision_stopped_speed:
                at_fault = False  # the ego stands still
            elif not tracks.is_agent[a] or tracks.first_speed[a] <= config.collision_stopped_speed:
                at_fault = True  # the other stands still
            elif _relative_angle(fp.states[k, t, :3], tracks.state[obs, a, :2]) > behind:
                at_fault = False  # hit from behind
            elif shapely.intersects(
                shapely.linestrings(fp.coords[k, t, [FRONT_LEFT, FRONT_RIGHT]]), agent_polys[obs, a]
            ):
                at_fault = True  # front bumper
            else:
                at_fault = bool(fp.multiple_lanes[k, t] or fp.off_road[k, t])  # lateral
            if at_fault:
                nc[k] = min(nc[k], 0.0 if tracks.is_agent[a] else config.static_collision_score)
                first[k] = min(first[k], t)
            else:
                ignored[k].add(a)
    return nc, first


def _time_to_collision(
    fp: _Footprints, inputs: PDMSInputs, config: PDMSConfig
) -> tuple[np.ndarray, np.ndarray]:
    """TTC (K,) and the first violating step (K,): constant-velocity projections of the footprint."""
    tracks, agent_polys = inputs.tracks, inputs.polygons
    K, T = fp.speed.shape
    ahead, behind = np.deg2rad(config.ahead_angle_deg), np.deg2rad(config.behind_angle_deg)
    in_intersection = (
        shapely.contains_xy(inputs.intersection, fp.states[..., S_X], fp.states[..., S_Y])
        if inputs.intersection is not None
        else np.zeros((K, T), dtype=bool)
    )
    heading = fp.states[..., S_YAW]
    dxy = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * fp.speed[..., None]  # (K, T, 2)
    ttc, first = np.ones(K), np.full(K, np.inf)
    ignored: list[set[int]] = [set() for _ in range(K)]
    for t in range(T):
        for off in config.ttc_offsets:
            obs = min(t + off, len(agent_polys) - 1)
            moved = shapely.polygons(fp.coords[:, t, :4] + dxy[:, t, None] * off * config.step_s)  # (K,)
            hits = shapely.intersects(moved[:, None], agent_polys[obs][None, :])
            for k, a in zip(*np.nonzero(hits)):
                if a in ignored[k] or fp.speed[k, t] < config.ttc_stopped_speed:
                    continue
                angle = _relative_angle(fp.states[k, t, :3], tracks.state[obs, a, :2])
                special_area = fp.multiple_lanes[k, t] or fp.off_road[k, t] or in_intersection[k, t]
                if angle < ahead or (special_area and angle <= behind):
                    ttc[k] = 0.0
                    first[k] = min(first[k], t)
                else:
                    ignored[k].add(a)
    return ttc, first


def score_states(states: np.ndarray, inputs: PDMSInputs, config: PDMSConfig = PDMSConfig()) -> SubScores:
    """Sub-scores of K trajectories given as (K, T, 7) 10 Hz ego states on one scene."""
    coords = footprint_coords(states, config.vehicle)
    multiple_lanes, off_road = _ego_areas(coords, inputs)
    fp = _Footprints(
        states,
        coords,
        shapely.polygons(coords[..., :4, :]),
        np.hypot(states[..., S_VX], states[..., S_VY]),
        multiple_lanes,
        off_road,
    )
    nc, collision_step = _no_at_fault_collision(fp, inputs, config)
    dac = np.where(off_road.any(axis=1), 0.0, 1.0)
    # raw EP: progress of the footprint centre along the route, never negative
    start = inputs.route.project(shapely.points(coords[:, 0, CENTER]))
    end = inputs.route.project(shapely.points(coords[:, -1, CENTER]))
    progress = np.clip(end - start, 0.0, None)
    ttc, ttc_step = _time_to_collision(fp, inputs, config)
    checks = comfort_checks(states, config.step_s, config.comfort)
    comfort = np.all(np.stack(list(checks.values())), axis=0).astype(np.float64)
    return SubScores(nc, dac, ttc, comfort, progress, collision_step, ttc_step)


def normalised_progress(raw: np.ndarray, multiplier: np.ndarray, best: float, threshold: float) -> np.ndarray:
    """EP: progress x multiplier over max(itself, `best`); below the threshold 1 (0 if multiplier is 0)."""
    weighted = raw * multiplier
    top = np.maximum(weighted, best)
    ep = np.where(top > threshold, weighted / np.where(top > 0, top, 1.0), 1.0)
    return np.where((top <= threshold) & (multiplier == 0.0), 0.0, ep)


def combine(sub: SubScores, ep: np.ndarray, config: PDMSConfig = PDMSConfig()) -> dict[str, np.ndarray]:
    """Sub-scores and EP -> NC, DAC, EP, TTC, C, PDMS, each (K,)."""
    weights = config.progress_weight + config.ttc_weight + config.comfort_weight
    weighted = (
        config.progress_weight * ep + config.ttc_weight * sub.ttc + config.comfort_weight * sub.comfort
    ) / weights
    return {
        "NC": sub.nc,
        "DAC": sub.dac,
        "EP": ep,
        "TTC": sub.ttc,
        "C": sub.comfort,
        "PDMS": sub.multiplier * weighted,
    }


@dataclass
class Reference:
    """The reference planner's chosen proposal on one scene."""

    poses: np.ndarray  # (T, 3) dense rear-axle poses
    weighted_progress: float  # its raw progress x NC x DAC (m)
    index: int  # which speed-limit fraction


def reference_for(inputs: PDMSInputs, config: PDMSConfig = PDMSConfig()) -> Reference:
    """PDM-Closed-like selection: score every IDM proposal, keep the best one."""
    scene = inputs.scene
    proposals = idm_proposals(
        scene.route,
        float(np.nan_to_num(scene.velocity[0])),
        scene.speeds,
        inputs.polygons,
        inputs.tracks.state,
        inputs.tracks.is_agent,
        config.vehicle.length,
        config.vehicle.width,
        config.vehicle.rear_axle_to_center,
        num_steps=config.num_steps,
        step_s=config.step_s,
        config=config.reference,
    )
    states = ego_states(
        proposals, scene.velocity, scene.acceleration, config.step_s, config.lateral_acceleration
    )
    sub = score_states(states, inputs, config)
    weighted = sub.progress * sub.multiplier
    # as PDM-Closed: EP of each proposal relative to the best of them, then the best total score
    ep = normalised_progress(
        sub.progress, sub.multiplier, float(weighted.max()), config.progress_distance_threshold
    )
    best = int(np.argmax(combine(sub, ep, config)["PDMS"]))
    return Reference(proposals[best], float(weighted[best]), best)


def score_trajectories(
    poses: np.ndarray, inputs: PDMSInputs, reference: Reference, config: PDMSConfig = PDMSConfig()
) -> dict[str, np.ndarray]:
    """NC, DAC, EP, TTC, C, PDMS of K planned trajectories (K, P, 3) at pose_dt on one scene, (K,) each."""
    scene = inputs.scene
    dense = dense_poses(poses, config.pose_dt, config.step_s, config.horizon_s)
    states = ego_states(dense, scene.velocity, scene.acceleration, config.step_s, config.lateral_acceleration)
    sub = score_states(states, inputs, config)
    ep = normalised_progress(
        sub.progress, sub.multiplier, reference.weighted_progress, config.progress_distance_threshold
    )
    return combine(sub, ep, config)


def evaluate_pdms(
    methods: Mapping[str, np.ndarray], scenes: Sequence[Scene], config: PDMSConfig = PDMSConfig()
) -> dict[str, dict[str, float]]:
    """Mean NC, DAC, EP, TTC, C and PDMS (percent) per method over the scenes.

    methods: name -> (B, P, 3) planned poses at `config.pose_dt` for the B scenes (same order).
    The reference planner runs once per scene and every method is scored against it.
    """
    names = list(methods)
    for name in names:
        if len(methods[name]) != len(scenes):
            raise ValueError(f"{name}: {len(methods[name])} trajectories for {len(scenes)} scenes")
    per_scene = per_scene_pdms(methods, scenes, config)
    return {
        name: {m: 100.0 * float(np.mean(per_scene[name][m])) for m in METRICS}
        | {"scenes": float(len(scenes))}
        for name in names
    }


def per_scene_pdms(
    methods: Mapping[str, np.ndarray], scenes: Sequence[Scene], config: PDMSConfig = PDMSConfig()
) -> dict[str, dict[str, np.ndarray]]:
    """name -> metric -> (B,) per-scene values in [0, 1]."""
    names = list(methods)
    out = {name: {m: np.zeros(len(scenes)) for m in METRICS} for name in names}
    for b, scene in enumerate(scenes):
        inputs = prepare_inputs(scene, config)
        reference = reference_for(inputs, config)
        stacked = np.stack([np.asarray(methods[name][b], dtype=np.float64) for name in names])
        scores = score_trajectories(stacked, inputs, reference, config)
        for i, name in enumerate(names):
            for m in METRICS:
                out[name][m][b] = scores[m][i]
    return out
