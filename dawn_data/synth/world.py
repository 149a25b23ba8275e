"""The procedural driving world every synthetic corpus is written from.

One log is a two-lane road (one lane per direction, paved shoulders) whose curvature changes
piecewise-smoothly: straights, left and right bends of 60-400 m radius joined by clothoid ramps.
The ego drives its lane with a kinematic bicycle model: a curvature feed-forward plus lateral and
heading feedback steers it, IDM car-following behind a lead vehicle sets its speed, and a
lateral-acceleration limit slows it before tight bends. The lead sometimes brakes hard and then
recovers; oncoming traffic flows in the other lane; cars stand parked on the shoulders.

Everything the ego does follows from what a front camera sees (the bend ahead, the lead vehicle
and its brake lights), which is what makes the corpora learnable from the image.

Frames: global x, y in metres, yaw counter-clockwise from global x; ego-frame dynamics with
x forward, y left. The ego pose is the centre of its box on the ground (z = 0; the world is flat).
Everything is drawn from one numpy Generator seeded by (seed, index), so a log is reproducible.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely

from dawn_data.geometry import causal_derivative, rotate_to_ego
from dawn_data.geometry import wrap_angle as _wrap
from dawn_data.records import Agent
from dawn_data.synth.scenarios import offset_at, parse_scenarios, plan_scenarios

EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.084, 1.85, 1.56  # ego box; the ego pose is the box centre on the ground
EGO_FIELDS = ("x", "y", "z", "yaw", "vx", "vy", "ax", "ay", "yaw_rate")
EGO_WHEELBASE = 2.588
EGO_REAR_AXLE = 1.35  # rear axle behind the box centre (m); the bicycle model's reference point

ROAD_DS = 0.5  # centre-line sample spacing, m
MIN_RADIUS, MAX_RADIUS = 60.0, 400.0
MAX_HEADING_DRIFT = 1.2  # rad from the road's start heading: keeps every road a graph over that axis
ROAD_BEHIND_M = 120.0  # road kept behind the ego's start (rear cameras, traffic behind)
ROAD_AHEAD_M = 260.0  # road beyond the farthest point any vehicle reaches (render range, preview)
MAX_SPEED = 16.0  # no vehicle is faster (m/s); bounds how far a log can travel
LEAD_MAX_START_GAP = 60.0
REGION_COLUMNS = 16  # logs of a corpus are laid out on a grid of regions, this many per row
EPOCH_US = 1_530_000_000_000_000  # mid-2018, like the corpora the synthetic ones imitate
SUBSTEPS_HZ = 50.0  # internal integration rate; the log is sampled from it

# nuScenes categories with plausible size ranges (length, width, height), m
_SIZES = {
    "vehicle.car": ((3.9, 4.9), (1.72, 1.98), (1.42, 1.75)),
    "vehicle.truck": ((5.6, 8.5), (2.2, 2.5), (2.5, 3.4)),
    "vehicle.bus.rigid": ((10.0, 12.4), (2.5, 2.6), (3.0, 3.4)),
}


# ---------------------------------------------------------------------------------------------
# Road


@dataclass
class Road:
    """A two-lane road: centre line between the two directions, sampled every `ds` metres."""

    centerline: np.ndarray  # (M, 2) global xy
    heading: np.ndarray  # (M,) rad, continuous (not wrapped)
    curvature: np.ndarray  # (M,) 1/m, positive = turning left
    lane_width: float
    shoulder_width: float
    ds: float = ROAD_DS
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def length(self) -> float:
        return self.ds * (len(self.centerline) - 1)

    @property
    def half_width(self) -> float:
        """Centre line to the outer edge of a shoulder."""
        return self.lane_width + self.shoulder_width

    def _locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.clip(np.asarray(s, dtype=np.float64) / self.ds, 0.0, len(self.heading) - 1 - 1e-9)
        k = np.floor(u).astype(np.int64)
        return k, u - k

    def heading_at(self, s: np.ndarray | float) -> np.ndarray:
        k, t = self._locate(s)
        return self.heading[k] * (1 - t) + self.heading[k + 1] * t

    def curvature_at(self, s: np.ndarray | float) -> np.ndarray:
        k, t = self._locate(s)
        return self.curvature[k] * (1 - t) + self.curvature[k + 1] * t

    def point(self, s: np.ndarray | float, d: np.ndarray | float = 0.0) -> np.ndarray:
        """Global xy (..., 2) at arc length s and signed lateral offset d (left of the centre line > 0).

        The centre line is interpolated with cubic Hermite splines on the sampled headings, so
        positions of vehicles that follow the road are smooth enough to differentiate twice.
        """
        k, t = self._locate(s)
        p0, p1 = self.centerline[k], self.centerline[k + 1]
        h0, h1 = self.heading[k], self.heading[k + 1]
        m0 = self.ds * np.stack([np.cos(h0), np.sin(h0)], -1)
        m1 = self.ds * np.stack([np.cos(h1), np.sin(h1)], -1)
        t = t[..., None]
        t2, t3 = t * t, t * t * t
        c = (2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + t) * m0 + (-2 * t3 + 3 * t2) * p1 + (t3 - t2) * m1
        h = self.heading_at(s)
        d = np.asarray(d, dtype=np.float64)[..., None]
        return c + d * np.stack([-np.sin(h), np.cos(h)], -1)

    def project(self, xy: np.ndarray, hint: int | None = None, window: int = 60) -> tuple[float, float]:
        """(s, d) of one global point: arc length along the centre line and signed lateral offset.

        With `hint` (a sample index near the answer) only `window` samples around it are searched.
        """
        xy = np.asarray(xy, dtype=np.float64)
        lo, hi = (0, len(self.heading)) if hint is None else (max(0, hint - window), hint + window)
        diff = xy - self.centerline[lo:hi]
        k = lo + int(np.argmin(np.einsum("ij,ij->i", diff, diff)))
        h = self.heading[k]
        dx, dy = xy - self.centerline[k]
        along = math.cos(h) * dx + math.sin(h) * dy
        side = -math.sin(h) * dx + math.cos(h) * dy
        return k * self.ds + along, side

    def _strip(self, d_right: float, d_left: float) -> shapely.Polygon:
        s = np.arange(len(self.heading)) * self.ds
        right, left = self.point(s, d_right), self.point(s, d_left)
        return shapely.Polygon(np.vstack([right, left[::-1]]))

    def drivable_area(self) -> shapely.Polygon:
        """Both lanes and both shoulders, global frame."""
        if "drivable" not in self._cache:
            self._cache["drivable"] = self._strip(-self.half_width, self.half_width)
        return self._cache["drivable"]

    def lanes(self) -> dict[str, shapely.Polygon]:
        """The ego's lane (right of the centre line, in the driving direction) and the oncoming one."""
        if "lanes" not in self._cache:
            self._cache["lanes"] = {
                "ego_lane": self._strip(-self.lane_width, 0.0),
                "oncoming_lane": self._strip(0.0, self.lane_width),
            }
        return self._cache["lanes"]

    def lane_markings(self) -> dict[str, np.ndarray]:
        """Polylines (K, 2): the dashed centre line and the two solid lane-edge lines."""
        s = np.arange(len(self.heading)) * self.ds
        return {
            "center": self.point(s, 0.0),
            "left_edge": self.point(s, self.lane_width),
            "right_edge": self.point(s, -self.lane_width),
        }

    def lane_centerlines(self) -> dict[str, np.ndarray]:
        """(K, 2) centre line of each lane, ordered in that lane's direction of travel."""
        s = np.arange(len(self.heading)) * self.ds
        return {
            "ego_lane": self.point(s, -self.lane_width / 2),
            "oncoming_lane": self.point(s[::-1], self.lane_width / 2),
        }

    def center_dashes(self, dash: float = 3.0, gap: float = 6.0) -> np.ndarray:
        """(D, 2) arc-length intervals [s_start, s_end] of the centre line's painted dashes."""
        starts = np.arange(0.0, self.length - dash, dash + gap)
        return np.stack([starts, starts + dash], -1)


def make_road(
    curvature: np.ndarray,
    lane_width: float,
    shoulder_width: float,
    origin: tuple[float, float] = (0.0, 0.0),
    heading0: float = 0.0,
    ds: float = ROAD_DS,
) -> Road:
    """Integrate a curvature profile (M,) sampled every `ds` metres into a road starting at `origin`."""
    curvature = np.asarray(curvature, dtype=np.float64)
    heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * ds)])
    mid = 0.5 * (heading[1:] + heading[:-1])  # the chord of a short arc points along its mid heading
    steps = ds * np.stack([np.cos(mid), np.sin(mid)], -1)
    centerline = np.asarray(origin, dtype=np.float64) + np.vstack([[0.0, 0.0], np.cumsum(steps, 0)])
    return Road(centerline, heading, curvature, float(lane_width), float(shoulder_width), ds)


def _curvature_profile(rng: np.random.Generator, n: int, ds: float) -> np.ndarray:
    """Straights and bends of 60-400 m radius joined by linear curvature ramps (clothoids)."""
    kappa = np.empty(n)
    i, k_now, heading = 0, 0.0, 0.0
    while i < n:
        ramp = max(2, int(rng.uniform(12.0, 35.0) / ds))
        if rng.random() < 0.25:
            target, hold = 0.0, rng.uniform(20.0, 110.0)
        else:
            # uniform in curvature, so tight bends (where the ego must slow down) are common
            curv = rng.uniform(1.0 / MAX_RADIUS, 1.0 / MIN_RADIUS)
            target, hold = rng.choice([-1.0, 1.0]) * curv, rng.uniform(20.0, 120.0)
        hold_n = max(1, int(hold / ds))
        # a bend that would turn the road too far from its start heading turns the other way (or not at
        # all): the road then never comes back on itself
        for k_t in (target, -target, 0.0):
            seg = np.concatenate([np.linspace(k_now, k_t, ramp, endpoint=False), np.full(hold_n, k_t)])
            if abs(heading + seg.sum() * ds) <= MAX_HEADING_DRIFT:
                break
        seg = seg[: n - i]
        kappa[i : i + len(seg)] = seg
        heading += seg.sum() * ds
        i += len(seg)
        k_now = k_t
    return kappa


def road_length(seconds: float) -> float:
    """Length of every road of a corpus with logs of `seconds`: the same for all its logs."""
    return ROAD_BEHIND_M + MAX_SPEED * seconds + LEAD_MAX_START_GAP + ROAD_AHEAD_M


def region_origin(index: int, seconds: float) -> tuple[float, float]:
    """Where log `index` starts its road: the centre of its own square cell of a grid of regions.

    A road of length L stays within L of its start, and cells are wider than 2 L, so no two logs
    overlap and every coordinate is positive (map rasters put the global origin at a corner).
    """
    spacing = region_size(seconds)
    return (index % REGION_COLUMNS + 0.5) * spacing, (index // REGION_COLUMNS + 0.5) * spacing


def region_size(seconds: float) -> float:
    """Side of the square map region each log of `seconds` owns, m."""
    return 1000.0 * math.ceil((2.0 * road_length(seconds) + 200.0) / 1000.0)


def _speed_envelope(v_limit: np.ndarray, decel: float, ds: float, forward: bool) -> np.ndarray:
    """The highest speed at each sample from which a vehicle can still slow to `v_limit` ahead.

    Driving towards larger s (`forward`), a bend at s' bounds the speed at s < s' by
    sqrt(v_limit(s')^2 + 2 decel (s' - s)); one backward sweep takes the minimum over all s'.
    """
    v2 = np.square(v_limit)
    out = v2.copy()
    idx = range(len(v2) - 2, -1, -1) if forward else range(1, len(v2))
    step = 1 if forward else -1
    budget = 2.0 * decel * ds
    for k in idx:
        out[k] = min(out[k], out[k + step] + budget)
    return np.sqrt(out)


# ---------------------------------------------------------------------------------------------
# Tracks and logs


@dataclass
class Track:
    """One vehicle of a log, sampled at every simulation step."""

    track_id: str  # stable unique hex id within the log
    category: str  # nuScenes category name
    role: str  # "lead" | "oncoming" | "parked", and with scenarios "pedestrian" | "stopped" | "cutin"
    length: float
    width: float
    height: float
    states: np.ndarray  # (N, 5) x, y, yaw, vx, vy (global); NaN rows where absent
    brake: np.ndarray | None = None  # (N,) bool: brake lights on (decelerating, or held at a stop)
    color: tuple[int, int, int] = (160, 160, 160)  # body paint, RGB
    blinker: np.ndarray | None = None  # (N,) bool: its indicator lamps lit (the blink phase included)
    indicator: str | None = None  # which lamps blink: "hazard" (all four) or "left"

    def present(self, i: int) -> bool:
        return bool(np.isfinite(self.states[i, 0]))


@dataclass
class SynthLog:
    """One simulated drive: the ego's path, the traffic around it and the road it is on."""

    name: str
    seed: int
    hz: float
    t_us: np.ndarray  # (N,) int64 microseconds
    ego: np.ndarray  # (N, 9) columns EGO_FIELDS
    tracks: list[Track]
    road: Road
    map_location: str
    index: int = 0
    lead_brake_events: list[tuple[float, float]] = field(default_factory=list)  # (start_s, decel m/s^2)
    scenario: str | None = None  # the log's scenario family (dawn_data.synth.scenarios), None: plain
    signals: list = field(default_factory=list)  # scenarios.Signal, states filled per step
    crossings: list = field(default_factory=list)  # scenarios.Crossing
    stopped: list = field(default_factory=list)  # scenarios.StoppedCar
    families: np.ndarray | None = None  # (N,) the family in play at every step; None without scenarios
    reaction: float = 0.0  # s: the ego driver's reaction time to scenario events (scenarios.REACTION_S)

    @property
    def n(self) -> int:
        return len(self.t_us)

    def facts_at(self, i: int, preview_m: float = 60.0) -> dict[str, float | bool | str | None]:
        """What a driver sees at step i, for captions and analysis (not used by the simulation).

        `bend_radius_m` is the signed radius (left > 0) of the tightest bend within `preview_m` of road
        ahead, None on a straight; `lead_gap_m` is bumper to bumper along the ego's lane, None without
        a lead.
        """
        x, y, _, yaw, vx = self.ego[i, :5]
        s, d = self.road.project((x, y))
        ahead = np.arange(s, min(s + preview_m, self.road.length), self.road.ds)
        kappa = self.road.curvature_at(ahead) if len(ahead) else np.zeros(1)
        k = int(np.argmax(np.abs(kappa)))
        facts: dict[str, float | bool | str | None] = {
            "speed_mps": float(vx),
            "accel_mps2": float(self.ego[i, 6]),
            "bend_radius_m": float(1.0 / kappa[k]) if abs(kappa[k]) >= 1.0 / MAX_RADIUS else None,
            "bend_distance_m": float(ahead[k] - s)
            if len(ahead) and abs(kappa[k]) >= 1.0 / MAX_RADIUS
            else None,
            "lead_category": None,
            "lead_gap_m": None,
            "lead_speed_mps": None,
            "lead_braking": False,
        }
        for tr in self.tracks:
            if tr.role == "lead" and tr.present(i):
                s_lead, _ = self.road.project(tr.states[i, :2], int(s / self.road.ds), window=400)
                facts["lead_category"] = tr.category
                # arc length along the ego's lane, which is longer than the centre line's outside a bend
                ss = np.linspace(s, s_lead, 64)
                along = float(np.mean(1.0 - d * self.road.curvature_at(ss)) * (s_lead - s))
                facts["lead_gap_m"] = along - (EGO_LENGTH + tr.length) / 2
                facts["lead_speed_mps"] = float(np.hypot(tr.states[i, 3], tr.states[i, 4]))
                facts["lead_braking"] = bool(tr.brake[i]) if tr.brake is not None else False
        near = [a for a in self.agents_at(i) if np.hypot(a.x - x, a.y - y) < 50.0]
        tracks = {t.track_id: t for t in self.tracks}
        facts["oncoming_within_50m"] = sum(tracks[a.track_id].role == "oncoming" for a in near)
        facts["parked_within_50m"] = sum(tracks[a.track_id].role == "parked" for a in near)
        return facts

    def agents_at(self, i: int) -> list[Agent]:
        """Global boxes present at step i; box centre z = height / 2 (the ground is z = 0)."""
        out = []
        for tr in self.tracks:
            if not tr.present(i):
                continue
            x, y, yaw, vx, vy = (float(v) for v in tr.states[i])
            z = tr.height / 2
            out.append(Agent(tr.track_id, tr.category, x, y, z, tr.length, tr.width, tr.height, yaw, vx, vy))
        return out


def _track_id(seed: int, index: int, k: int) -> str:
    return hashlib.sha1(f"synth/{seed}/{index}/{k}".encode()).hexdigest()


def _size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    (l0, l1), (w0, w1), (h0, h1) = _SIZES[category]
    return rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1)


def _paint(rng: np.random.Generator) -> tuple[int, int, int]:
    palette = [
        (225, 225, 228),
        (30, 30, 34),
        (128, 130, 136),
        (175, 178, 182),
        (150, 25, 30),
        (25, 55, 120),
        (40, 90, 60),
        (200, 170, 40),
        (95, 60, 40),
        (60, 120, 170),
    ]
    base = np.array(palette[int(rng.integers(len(palette)))], dtype=np.float64)
    return tuple(int(c) for c in np.clip(base + rng.normal(0, 8, 3), 0, 255))


FREE_ROAD_DECEL = 3.0  # m/s^2: the hardest a driver slows on an open road to meet a lower desired speed
JERK_UP, JERK_DOWN = 4.0, 15.0  # m/s^3: how fast drivers change acceleration (braking is quicker)


def _idm_free(v: float, v0: float, a_max: float) -> float:
    return max(-FREE_ROAD_DECEL, a_max * (1.0 - (v / max(v0, 0.5)) ** 4))


def _follow_road(road: Road, s: np.ndarray, d: float, reverse: bool = False) -> np.ndarray:
    """(F, 3) x, y, yaw of a vehicle driving along the road at arc lengths s (F,) and offset d."""
    xy = road.point(s, d)
    yaw = road.heading_at(s) + (np.pi if reverse else 0.0)
    return np.concatenate([xy, yaw[..., None]], -1)


def _bend_speeds(kappa_abs: np.ndarray, a_lat: float, cap: float) -> np.ndarray:
    """Speed at which a bend of |curvature| gives lateral acceleration a_lat, capped."""
    return np.minimum(np.sqrt(a_lat / np.maximum(kappa_abs, 1e-6)), cap)


def _jerk_limited(a: float, a_cmd: float, dt: float, up: float = JERK_UP) -> float:
    return a + float(np.clip(a_cmd - a, -JERK_DOWN * dt, up * dt))


class _LeadDriver:
    """The vehicle ahead in the ego's lane: cruises at its own bend-limited speed and, at scheduled
    times, brakes hard (to a fraction of its speed, possibly to a stop), holds, then recovers."""

    def __init__(self, rng: np.random.Generator, road: Road, s: float, v: float, seconds: float) -> None:
        self.category = "vehicle.car" if rng.random() < 0.8 else "vehicle.truck"
        self.size = _size(rng, self.category)
        self.color = _paint(rng)
        self.s, self.v, self.a = s + self.size[0] / 2, v, 0.0
        self.cruise = float(np.clip(v * rng.uniform(0.8, 1.3), 4.0, 15.0))
        self.a_max = rng.uniform(1.0, 2.0)
        bends = _bend_speeds(np.abs(road.curvature), rng.uniform(1.8, 2.6), MAX_SPEED)
        self.envelope = _speed_envelope(bends, 1.5, road.ds, forward=True)
        self.s_grid = np.arange(len(road.curvature)) * road.ds
        self.events: list[dict[str, float]] = []
        if rng.random() < 0.55 and seconds > 7.0:
            t0 = rng.uniform(2.0, max(2.5, seconds - 5.0))
            starts = [t0]
            if seconds - t0 > 11.0 and rng.random() < 0.4:
                starts.append(t0 + rng.uniform(6.0, seconds - t0 - 4.0))
            for t in starts:
                self.events.append(
                    {
                        "t": t,
                        "decel": rng.uniform(3.5, 7.0),
                        "floor": rng.uniform(0.0, 0.5),  # brake down to this fraction of the speed
                        "max_dur": rng.uniform(1.0, 3.0),
                        "hold": rng.uniform(0.5, 3.0),
                    }
                )
        self.phase, self.event, self.t_phase, self.v_floor = "cruise", 0, 0.0, 0.0

    def step(self, t: float, dt: float) -> None:
        v = self.v
        ev = self.events[self.event] if self.event < len(self.events) else None
        if self.phase == "cruise" and ev is not None and t >= ev["t"]:
            self.phase, self.t_phase, self.v_floor = "brake", t, v * ev["floor"]
        if self.phase == "brake":
            a_cmd = -ev["decel"]
            if v <= self.v_floor + 0.05 or t - self.t_phase > ev["max_dur"]:
                self.phase, self.t_phase = "hold", t
        if self.phase == "hold":
            a_cmd = -0.5 if v > 0.0 else 0.0
            if t - self.t_phase > ev["hold"]:
                self.phase, self.event = "cruise", self.event + 1
        if self.phase == "cruise":
            v0 = min(self.cruise, float(np.interp(self.s, self.s_grid, self.envelope)))
            a_cmd = _idm_free(v, v0, self.a_max)
        self.a = _jerk_limited(self.a, a_cmd, dt, up=2 * JERK_UP)
        if v <= 0.0 and self.a < 0.0:
            self.a = 0.0
        self.v = max(0.0, v + self.a * dt)
        self.s += self.v * dt


class _EgoDriver:
    """The ego: IDM car-following with a bend-limited desired speed, lane keeping by curvature
    feed-forward plus critically damped lateral and heading feedback, a steering actuator with lag
    and rate limit, and a kinematic bicycle model about the rear axle."""

    def __init__(self, rng: np.random.Generator, road: Road, s: float) -> None:
        self.road = road
        self.s_grid = np.arange(len(road.curvature)) * road.ds
        bends = _bend_speeds(np.abs(road.curvature), rng.uniform(1.6, 2.4), MAX_SPEED)
        self.envelope = _speed_envelope(bends, 1.2, road.ds, forward=True)
        self.cruise = rng.uniform(7.0, MAX_SPEED)
        self.idm_a, self.idm_b = rng.uniform(1.0, 2.0), rng.uniform(1.8, 2.6)
        self.idm_t, self.idm_s0 = rng.uniform(1.1, 1.8), rng.uniform(2.0, 3.0)
        self.d_lane = -road.lane_width / 2
        self.v = min(rng.uniform(4.0, 15.0), float(np.interp(s, self.s_grid, self.envelope)))
        self.a = 0.0
        yaw = float(road.heading_at(s))
        rear = road.point(s, self.d_lane) - EGO_REAR_AXLE * np.array([math.cos(yaw), math.sin(yaw)])
        self.xr, self.yr, self.yaw = float(rear[0]), float(rear[1]), yaw
        self.delta = math.atan(EGO_WHEELBASE * float(road.curvature_at(s)))
        # a slow, small drift of the lateral position within the lane, as human drivers have
        self.wander, self.wander_tau, self.wander_sigma = 0.0, 4.0, rng.uniform(0.03, 0.12)
        self.rng = rng
        self.hint = int(s / road.ds)
        self.s_rear, self.d_rear = road.project((self.xr, self.yr), self.hint)
        # set by scenarios only: a lateral path through the oncoming lane and a speed cap meanwhile
        self.offset_path: list[tuple[float, float, float, float]] | None = None
        self.v_cap = math.inf

    def centre(self) -> tuple[float, float, float]:
        return (
            self.xr + EGO_REAR_AXLE * math.cos(self.yaw),
            self.yr + EGO_REAR_AXLE * math.sin(self.yaw),
            self.yaw,
        )

    @property
    def s(self) -> float:
        """Arc length of the box centre along the road."""
        return self.s_rear + EGO_REAR_AXLE

    def _interaction(self, v: float, gap: float, v_other: float) -> float:
        """IDM's braking term for an obstacle `gap` m ahead (bumper to bumper) moving at v_other."""
        dv = v - v_other
        s_star = self.idm_s0 + max(0.0, v * self.idm_t + v * dv / (2 * math.sqrt(self.idm_a * self.idm_b)))
        return self.idm_a * (s_star / max(gap, 0.1)) ** 2

    def step(
        self, dt: float, lead: _LeadDriver | None, obstacles: Sequence[tuple[float, float]] = ()
    ) -> None:
        """One step; `obstacles` (gap m, speed m/s) are what scenarios make the ego stop or follow for."""
        road, v = self.road, self.v
        v0 = min(self.cruise, float(np.interp(self.s, self.s_grid, self.envelope)))
        if self.v_cap < v0:
            v0 = self.v_cap
        free = a_cmd = _idm_free(v, v0, self.idm_a)
        if lead is not None:
            gap = lead.s - self.s - (EGO_LENGTH + lead.size[0]) / 2
            a_cmd -= self._interaction(v, gap, lead.v)
        for gap, v_other in obstacles:
            a_cmd = min(a_cmd, free - self._interaction(v, gap, v_other))
        self.a = _jerk_limited(self.a, float(np.clip(a_cmd, -9.0, self.idm_a)), dt)
        if v <= 0.0 and self.a < 0.0:
            self.a = 0.0

        tau, rate = 0.12, 0.5  # steering lag (s) and rate limit (rad/s)
        noise = self.rng.normal()
        self.wander += (
            -self.wander / self.wander_tau * dt
            + self.wander_sigma * math.sqrt(2 * dt / self.wander_tau) * noise
        )
        if self.offset_path is None:
            e_d = self.d_rear - (self.d_lane + self.wander)
            e_h = float(_wrap(np.array(self.yaw - road.heading_at(self.s_rear))))
            kappa_ff = float(road.curvature_at(self.s_rear + v * tau + EGO_REAR_AXLE))
        else:  # follow the offset path: its slope and bend feed forward like the road's
            d_ref, slope, bend = offset_at(self.offset_path, self.s_rear + v * tau)
            e_d = self.d_rear - d_ref
            e_h = float(_wrap(np.array(self.yaw - road.heading_at(self.s_rear) - math.atan(slope))))
            kappa_ff = float(road.curvature_at(self.s_rear + v * tau + EGO_REAR_AXLE)) + bend
        delta_cmd = math.atan(EGO_WHEELBASE * (kappa_ff - 0.012 * e_d - 0.22 * e_h))
        self.delta += float(np.clip((delta_cmd - self.delta) * dt / tau, -rate * dt, rate * dt))

        self.xr += v * math.cos(self.yaw) * dt
        self.yr += v * math.sin(self.yaw) * dt
        self.yaw += v * math.tan(self.delta) / EGO_WHEELBASE * dt
        self.v = max(0.0, v + self.a * dt)
        self.s_rear, self.d_rear = road.project((self.xr, self.yr), self.hint)
        self.hint = int(self.s_rear / road.ds)


def _oncoming_flow(
    rng: np.random.Generator, road: Road, seconds: float
) -> tuple[np.ndarray, list[tuple[str, tuple[float, float, float]]], np.ndarray]:
    """Oncoming vehicles' start arc lengths, (category, size) each, and the flow's speed per road sample.

    Every oncoming vehicle's speed is one function of s (slower in bends), so none catches another.
    """
    v_flow = rng.uniform(6.0, 14.0)
    limit = _bend_speeds(np.abs(road.curvature), rng.uniform(1.8, 2.6), v_flow)
    speed = np.minimum(
        _speed_envelope(limit, 1.5, road.ds, forward=False),  # they drive towards smaller s
        _speed_envelope(limit, 1.0, road.ds, forward=True),  # speeding up again after a bend
    )
    mean_gap = rng.uniform(2.5, 15.0)  # seconds between oncoming vehicles: the log's traffic density
    starts, meta = [], []
    s = float(rng.uniform(0.0, 40.0))
    s_end = road.length + v_flow * (seconds + 1.0)  # vehicles that enter the road during the log
    while s < s_end:
        cat = str(rng.choice(["vehicle.car", "vehicle.truck", "vehicle.bus.rigid"], p=[0.75, 0.18, 0.07]))
        size = _size(rng, cat)
        starts.append(s)
        meta.append((cat, size))
        s += v_flow * max(2.5, rng.exponential(mean_gap)) + size[0]
    return np.array(starts, dtype=np.float64), meta, speed


def _parked_cars(rng: np.random.Generator, road: Road, n: int, new_id) -> list[Track]:
    """Cars parked along both shoulders, near the outer edge, facing their side's direction of travel."""
    out = []
    for side in (-1.0, 1.0):
        if rng.random() < 0.2:
            continue
        mean_gap = rng.uniform(15.0, 150.0)
        s = float(rng.uniform(0.0, mean_gap))
        while s < road.length - 10.0:
            length, width, height = _size(rng, "vehicle.car")
            s += length / 2
            d = side * (road.lane_width + road.shoulder_width - width / 2 - 0.15)
            yaw = float(road.heading_at(s)) + (np.pi if side > 0 else 0.0) + rng.normal(0, 0.01)
            x, y = road.point(s, d)
            states = np.tile([x, y, float(_wrap(np.array(yaw))), 0.0, 0.0], (n, 1))
            brake = np.zeros(n, dtype=bool)
            out.append(
                Track(new_id(), "vehicle.car", "parked", length, width, height, states, brake, _paint(rng))
            )
            s += length / 2 + 1.0 + rng.exponential(mean_gap)
    return out


def _ego_table(pose: np.ndarray, dt: float, sample: np.ndarray) -> np.ndarray:
    """(F, 3) finely sampled x, y, yaw -> (N, 9) EGO_FIELDS at `sample`, dynamics by differentiating
    the pose causally (each fine step from itself and the steps before it, never a later one):
    velocity and acceleration of the box centre in the ego frame, and the yaw rate.

    The simulation starts one log step before the first sample; at 50 Hz and above that is a single
    fine step, too little past for an acceleration at the first sample, which then takes the value
    of the first fine step that has one (one fine step later).
    """
    t = np.arange(len(pose)) * dt
    yaw = np.unwrap(pose[:, 2])
    vel = causal_derivative(t, pose[:, :2])  # (F, 2) global
    acc = causal_derivative(t, vel)
    yaw_rate = causal_derivative(t, yaw)
    for signal in (vel, acc, yaw_rate):
        first = int(np.argmax(np.all(np.isfinite(signal.reshape(len(t), -1)), axis=1)))
        signal[:first] = signal[first]
    ego = np.zeros((len(sample), len(EGO_FIELDS)))
    ego[:, 0:2] = pose[sample, :2]
    ego[:, 3] = _wrap(yaw[sample])
    ego[:, 4:6] = np.stack(rotate_to_ego(vel[:, 0], vel[:, 1], yaw), -1)[sample]
    ego[:, 6:8] = np.stack(rotate_to_ego(acc[:, 0], acc[:, 1], yaw), -1)[sample]
    ego[:, 8] = yaw_rate[sample]
    return ego


def simulate_log(
    seed: int,
    index: int,
    seconds: float = 20.0,
    hz: float = 10.0,
    scenarios: str | Sequence[str] | None = (),
) -> SynthLog:
    """Simulate log `index` of the corpus `seed`: deterministic in (seed, index, seconds, hz, scenarios).

    `scenarios` names the scenario families the corpus has ('light,pedestrian', a sequence, or
    'all'; see dawn_data.synth.scenarios); with none the log is the plain world's.
    """
    families = parse_scenarios(scenarios)
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be non-negative, got seed={seed}, index={index}")
    if seconds <= 0 or hz <= 0:
        raise ValueError(f"seconds and hz must be positive, got seconds={seconds}, hz={hz}")
    rng = np.random.default_rng([0x5D7A_3E11, seed, index])
    ids = itertools.count()

    def new_id() -> str:
        return _track_id(seed, index, next(ids))

    n = max(2, int(round(seconds * hz)))
    sub = max(1, math.ceil(SUBSTEPS_HZ / hz))
    dt = 1.0 / (hz * sub)
    # one extra log step of integration on each side, so that derivatives at the first and last
    # samples are central differences too; fine step `sub` is t = 0
    n_fine = (n + 1) * sub + 1
    sample = sub + sub * np.arange(n)

    m = int(road_length(seconds) / ROAD_DS) + 1
    lane_w, shoulder_w = rng.uniform(3.2, 3.8), rng.uniform(2.2, 3.0)
    heading0 = rng.uniform(-np.pi, np.pi)
    curvature = _curvature_profile(rng, m, ROAD_DS)
    road = make_road(curvature, lane_w, shoulder_w, region_origin(index, seconds), heading0)

    ego = _EgoDriver(rng, road, ROAD_BEHIND_M)
    lead = None
    if rng.random() < 0.85:
        gap = min(ego.idm_s0 + ego.v * ego.idm_t * rng.uniform(0.8, 2.2), LEAD_MAX_START_GAP - 15.0)
        v_lead = float(np.clip(ego.v * rng.uniform(0.7, 1.2), 3.0, MAX_SPEED))
        lead = _LeadDriver(rng, road, ego.s + EGO_LENGTH / 2 + gap, v_lead, seconds)
        lead_id = new_id()
    onc, onc_meta, onc_speed = _oncoming_flow(rng, road, seconds)
    s_grid = np.arange(m) * ROAD_DS
    runner = None
    plan = plan_scenarios(
        families,
        seed,
        index,
        ego.s,
        ego.cruise * seconds,
        lane_w,
        shoulder_w,
        lambda r: _size(r, "vehicle.car"),
    )
    if families:
        from dawn_data.synth.scenario_sim import ScenarioRunner  # it builds on this module

        if plan.family is not None:
            lead = None  # the scenario is what the ego meets; a lead would drive through it
        if plan.family == "stopped":  # thinner oncoming traffic: gaps to overtake through come up
            keep = np.random.default_rng([0x5CE7_0C0C, seed, index]).random(len(onc)) < 0.4
            onc, onc_meta = onc[keep], [m for m, k in zip(onc_meta, keep) if k]
        runner = ScenarioRunner(plan, road, n_fine, dt, sub)
        onc_len = np.array([size[0] for _, size in onc_meta])

    ego_fine = np.empty((n_fine, 3))
    lead_fine = np.full(n_fine, np.nan)
    onc_fine = np.empty((n_fine, len(onc)))
    for f in range(n_fine):
        ego_fine[f] = ego.centre()
        onc_fine[f] = onc
        if lead is not None:
            lead_fine[f] = lead.s
            lead.step((f - sub) * dt, dt)
        if runner is None:
            ego.step(dt, lead)
        else:
            ego.step(
                dt, lead, runner.step(f, (f - sub) * dt, ego, onc, onc_len, np.interp(onc, s_grid, onc_speed))
            )
        if len(onc):
            onc = onc - np.interp(onc, s_grid, onc_speed) * dt

    def states_from(pose: np.ndarray) -> np.ndarray:  # (F, 3) fine x, y, yaw -> (N, 5)
        v = causal_derivative(np.arange(len(pose)) * dt, pose[:, :2])  # velocity from the past only
        return np.concatenate([pose[sample, :2], _wrap(pose[sample, 2:3]), v[sample]], -1)

    t_fine = np.arange(n_fine) * dt

    def speed_of(s: np.ndarray) -> np.ndarray:  # (F,) fine position along the road -> speed, from the past
        return causal_derivative(t_fine, s, order=1)  # NaN at the first fine steps, before the log starts

    def brake_from(speed: np.ndarray) -> np.ndarray:  # (F,) fine speed -> (N,) brake lights on
        decel = causal_derivative(t_fine, speed, order=1)  # a lamp at t reads nothing after t
        return ((decel < -0.8) | (speed < 0.3))[sample]

    tracks: list[Track] = []
    if lead is not None:
        pose = _follow_road(road, lead_fine, ego.d_lane)
        brake = brake_from(speed_of(lead_fine))
        tracks.append(Track(lead_id, lead.category, "lead", *lead.size, states_from(pose), brake, lead.color))
    for j, (cat, size) in enumerate(onc_meta):
        s_j = onc_fine[:, j]
        on_road = (s_j[sample] > size[0]) & (s_j[sample] < road.length - size[0])
        if not on_road.any():
            continue
        states = states_from(_follow_road(road, s_j, lane_w / 2, reverse=True))
        states[~on_road] = np.nan
        brake = brake_from(-speed_of(s_j)) & on_road
        tracks.append(Track(new_id(), cat, "oncoming", *size, states, brake, _paint(rng)))
    tracks.extend(_parked_cars(rng, road, n, new_id))
    families_at = None
    if runner is not None:
        tracks = _clear_sites(
            tracks,
            plan,
            road,
            runner.tracks(sample, hz, new_id, states_from, brake_from, lambda: _paint(rng)),
        )
        runner.signal_states(hz, n)
        families_at = runner.families(sample)

    t_us = EPOCH_US + index * 3_600_000_000 + np.round(np.arange(n) * 1e6 / hz).astype(np.int64)
    return SynthLog(
        name=f"synth-{seed:04d}-{index:04d}",
        seed=seed,
        hz=float(hz),
        t_us=t_us.astype(np.int64),
        ego=_ego_table(ego_fine, dt, sample),
        tracks=tracks,
        road=road,
        map_location=f"synth-town-{seed}",
        index=index,
        lead_brake_events=[(ev["t"], ev["decel"]) for ev in lead.events] if lead is not None else [],
        scenario=plan.family,
        signals=plan.signals,
        crossings=plan.crossings,
        stopped=plan.stopped,
        families=families_at,
        reaction=plan.reaction,
    )


def _clear_sites(tracks: list[Track], plan, road: Road, actors: list[Track]) -> list[Track]:
    """The log's tracks with the scenario's actors added, minus parked cars standing at a site and
    oncoming vehicles that would drive through a pedestrian (neither reacts to the scenario)."""
    sites = np.array(plan.site_positions())
    keep = []
    walkers = [a for a in actors if a.role == "pedestrian"]
    for tr in tracks:
        if tr.role == "parked" and len(sites):
            s, _ = road.project(tr.states[0, :2])
            if np.min(np.abs(sites - s)) < 15.0 + tr.length:
                continue
        if tr.role == "oncoming" and walkers:
            clash = False
            for w in walkers:
                dist = np.hypot(*(tr.states[:, :2] - w.states[:, :2]).T)
                clash |= bool(np.nanmin(np.where(np.isfinite(dist), dist, np.inf)) < 5.0)
            if clash:
                continue
        keep.append(tr)
    return keep + actors
