"""Scenarios of the procedural world whose outcome only the camera shows.

Four families, switched on per corpus (`simulate_log(..., scenarios=...)`; none by default, when the
world is exactly the plain one):

* `light`: signalised stop lines. A gantry over the ego lane beyond the junction carries a large
  three-lamp head, in view from 60 m before the line to the line itself,
  cycling green / amber / red with random durations and phase; the last FLASH_S of every green
  flashes (the green lamp blinks, as Austrian signals announce the amber), so the image shows a
  green about to end. The ego stops for red, for a flashing green or amber when it can do so
  comfortably, and goes on green.
* `pedestrian`: zebra crossings; pedestrians waiting on the right verge step onto the crossing
  when the ego is a random distance away, and the ego yields until they have left its half of
  the road.
* `stopped`: a car stopped in the ego lane with its hazard lights blinking, in view from far away;
  the ego's driver takes it in NOTICE_M before it (drawn per car), stops behind it, and overtakes
  through the oncoming lane when the oncoming traffic leaves a gap.
* `cutin`: a car parked on the right shoulder indicates and pulls out into the ego lane when the
  ego is a random distance away; the ego then follows it.

Every random quantity (where a log's sites are, the light phases, the trigger distances, the
driver's reaction time and notice distances) is drawn from its own generator seeded by (seed,
index), apart from the plain world's, so history and ego status cannot tell when an event comes:
only the image can.
Log i holds family i mod (k + 1) of the k switched on, the last being none (a plain log with its
lead vehicle), at sites spaced along the road.

The ego driver reacts to what a scenario shows after a reaction time (REACTION_S, drawn per log):
it acts on a light's state, a pedestrian stepping out, a parked car pulling out or a stopped car
coming within its notice distance as they were that long ago, as a human driver does. So the camera
shows an event before the ego's own motion does; without it the ego's speed and acceleration would
announce every event at the instant it happens. Pedestrians step out
only in front of a car that can still stop comfortably after that delay, and a parked car pulls out
only when the ego, keeping its speed that long, leaves it room.

`ScenarioRunner.families` labels each step with the family in play: the scenario site within
FAMILY_RANGE_M ahead of the ego's front bumper, else `bend` when the road within that range bends
(radius under MAX_RADIUS), else `straight`. The label reads the world at the step's time only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

FAMILIES = ("light", "pedestrian", "stopped", "cutin")
WINDOW_FAMILIES = ("straight", "bend", *FAMILIES)  # every label `family_at` gives
FAMILY_RANGE_M = 60.0  # a site this far ahead of the ego's front bumper (or less) is in play
PEDESTRIAN_CATEGORY = "human.pedestrian.adult"
PEDESTRIAN_SIZE = (0.55, 0.65, 1.75)  # length (walking direction), width, height, m
CROSSING_WIDTH = 4.0  # zebra crossing extent along the road, m
BLINK_PERIOD = 0.8  # indicator / hazard lamp period, s (half on, half off)
AMBER_S = 3.0
FLASH_S = 3.0  # the last seconds of every green, when the green lamp blinks
FLASH_PERIOD = 1.0  # s, dark for the first half: every 2 Hz frame pair shows the lamp on and off
STOP_COMFORT = 3.5  # m/s^2: the ego stops for amber only if this deceleration suffices
STOP_HARD = 6.0  # m/s^2: the hardest braking the ego plans for a red light or a pedestrian
OVERTAKE_SPEED = 7.0  # m/s: the ego's speed cap while in the oncoming lane
STANDOFF_M = 14.0  # the ego waits this far behind a stopped car, room to pull out
# The head stands on the far side of the junction, SIGNAL_SETBACK past the stop line: a head over the
# line leaves the top of a 70-degree front camera's image about 13 m before it (the red lamp first),
# so an ego waiting at the line could not see its light turn green. Its size keeps the lamps as many
# pixels from 60 m before the line as the earlier 1.1 x 3.2 m head over the line had.
SIGNAL_SETBACK = 16.0  # m past the stop line
SIGNAL_HEAD = (1.4, 4.0, 0.5)  # width, height, depth of the lamp housing, m: readable from 60 m at 256 px
SIGNAL_HEAD_BOTTOM = 4.4  # m above the ground
LAMP_SIZE = 1.05  # side of each lamp, m
REACTION_S = (0.8, 1.5)  # range of the ego driver's perception-reaction time, s (drawn per log)
# How close (from its rear bumper to the ego's front) a car standing in the lane is when the ego's
# driver takes it in, drawn per car. Its hazard lights are in the image from 150 m; a driver that
# answered from there would brake so gently, so early, that the ego's own deceleration told an
# ego-status planner of the car as soon as the camera did.
NOTICE_M = (45.0, 55.0)


def parse_scenarios(value: str | Iterable[str] | None) -> tuple[str, ...]:
    """'light,pedestrian' (or a sequence, or 'all') -> the families in FAMILIES order; '' -> ()."""
    if value is None:
        return ()
    names = (
        [v.strip() for v in value.split(",")] if isinstance(value, str) else [str(v).strip() for v in value]
    )
    names = [n for n in names if n]
    if names == ["all"]:
        return FAMILIES
    unknown = sorted(set(names) - set(FAMILIES))
    if unknown:
        raise ValueError(f"unknown scenario families {unknown}; known: {', '.join(FAMILIES)} (or all)")
    return tuple(f for f in FAMILIES if f in names)


@dataclass
class Signal:
    """A traffic light over the ego lane; its stop line is across the ego lane at `s_line`, its head
    at `s_head`, beyond the junction."""

    s_line: float
    green: float  # seconds of each phase
    amber: float
    red: float
    offset: float  # seconds into the cycle at t = 0
    states: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=object))  # (N,) per log step
    lamps: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=object))  # (N,) the lamp lit, or ''

    @property
    def s_head(self) -> float:
        """Where along the road the lamp housing stands."""
        return self.s_line + SIGNAL_SETBACK

    @property
    def period(self) -> float:
        return self.green + self.amber + self.red

    def state(self, t: float) -> tuple[str, int]:
        """(phase, cycle number) at time t (s); the phases are dawn_data.records.LIGHT_PHASES."""
        u = t + self.offset
        cycle = math.floor(u / self.period)
        phase = u - cycle * self.period
        if phase < self.green - FLASH_S:
            return "green", cycle
        if phase < self.green:
            return "flashing", cycle
        if phase < self.green + self.amber:
            return "amber", cycle
        return "red", cycle

    def lamp(self, t: float) -> str:
        """The lamp lit at time t: 'red', 'amber', 'green', or '' (a flashing green between flashes)."""
        state, _ = self.state(t)
        if state != "flashing":
            return state
        into = (t + self.offset) % self.period - (self.green - FLASH_S)
        return "green" if (into / FLASH_PERIOD) % 1.0 >= 0.5 else ""


@dataclass
class Crossing:
    """A zebra crossing across both lanes, centred at arc length `s`."""

    s: float
    trigger: float  # the pedestrians step out when the ego's front is this far before the crossing
    walkers: list[dict] = field(default_factory=list)  # per pedestrian: ds, delay, speed, d0


@dataclass
class StoppedCar:
    s: float  # box centre arc length, in the ego lane
    d: float
    size: tuple[float, float, float]
    blink_phase: float
    notice: float = math.inf  # the ego's driver takes it in when this close to its rear bumper, m


@dataclass
class CutIn:
    s: float  # parked box centre arc length on the right shoulder
    d_park: float
    size: tuple[float, float, float]
    trigger: float  # pulls out when the ego's front is this far behind its rear bumper
    wait: float  # seconds of indicating before it moves
    accel: float
    speed: float
    lateral_s: float  # seconds the move into the lane takes
    blink_phase: float


@dataclass
class ScenarioPlan:
    """What one log's scenario is: its family and sites (empty for a plain log)."""

    family: str | None
    reaction: float = 0.0  # the ego driver's reaction time to scenario events, s
    signals: list[Signal] = field(default_factory=list)
    crossings: list[Crossing] = field(default_factory=list)
    stopped: list[StoppedCar] = field(default_factory=list)
    cutins: list[CutIn] = field(default_factory=list)

    def site_positions(self) -> list[float]:
        return (
            [g.s_line for g in self.signals]
            + [c.s for c in self.crossings]
            + [c.s for c in self.stopped]
            + [c.s for c in self.cutins]
        )


def plan_scenarios(
    families: Sequence[str],
    seed: int,
    index: int,
    s_start: float,
    reach: float,
    lane_width: float,
    shoulder_width: float,
    car_size,
) -> ScenarioPlan:
    """Draw log `index`'s family and sites from the scenario generator of (seed, index).

    `reach` is how far past `s_start` sites may lie (what the ego can reach in the log);
    `car_size(rng)` draws a car's (length, width, height).
    """
    if not families:
        return ScenarioPlan(None)
    rng = np.random.default_rng([0x5CE7_A210, seed, index])
    # logs take the families in turn, and a plain log (car following) after each round: every
    # quarter of a corpus (its test split) holds them all; what happens when stays random
    options = [*families, None]
    family = options[index % len(options)]
    if family is None:
        return ScenarioPlan(None)
    # its own generator, so that the sites are where they were before drivers had a reaction time
    reaction = float(np.random.default_rng([0x5CE7_8EAC, seed, index]).uniform(*REACTION_S))
    plan = ScenarioPlan(family, reaction)
    # when a driver takes in a car standing in its lane has its own generator: the sites stay put
    notice = np.random.default_rng([0x5CE7_0071, seed, index])
    s = s_start + rng.uniform(35.0, 80.0)
    while s < s_start + reach:
        if family == "light":
            plan.signals.append(
                Signal(s, rng.uniform(5.0, 12.0), AMBER_S, rng.uniform(5.0, 12.0), rng.uniform(0.0, 30.0))
            )
        elif family == "pedestrian":
            walkers = [
                {
                    "ds": rng.uniform(-1.3, 1.3),
                    "delay": rng.uniform(0.0, 1.5),
                    "speed": rng.uniform(1.1, 1.7),
                    "d0": -(lane_width + shoulder_width + rng.uniform(0.5, 1.5)),
                }
                for _ in range(int(rng.integers(1, 4)))
            ]
            plan.crossings.append(Crossing(s, rng.uniform(25.0, 70.0), walkers))
        elif family == "stopped":
            size = car_size(rng)
            plan.stopped.append(
                StoppedCar(
                    s,
                    -lane_width / 2 + rng.uniform(-0.2, 0.2),
                    size,
                    rng.uniform(0, 1),
                    notice=float(notice.uniform(*NOTICE_M)),
                )
            )
        else:
            size = car_size(rng)
            plan.cutins.append(
                CutIn(
                    s,
                    -(lane_width + shoulder_width - size[1] / 2 - 0.15),
                    size,
                    trigger=rng.uniform(22.0, 55.0),
                    wait=rng.uniform(0.6, 1.5),
                    accel=rng.uniform(1.5, 2.8),
                    speed=rng.uniform(5.0, 9.0),
                    lateral_s=rng.uniform(2.5, 4.0),
                    blink_phase=rng.uniform(0, 1),
                )
            )
        s += rng.uniform(110.0, 180.0)
    return plan


def blinking(t: np.ndarray, phase: float) -> np.ndarray:
    """(N,) bool: an indicator lamp lit at times t (s)."""
    return ((np.asarray(t) / BLINK_PERIOD + phase) % 1.0) < 0.5


def smoothstep(u: np.ndarray | float) -> np.ndarray:
    """0 -> 1 over u in [0, 1] with zero slope at both ends (half a cosine)."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def offset_at(path: Sequence[tuple[float, float, float, float]], s: float) -> tuple[float, float, float]:
    """(d, dd/ds, d2d/ds2) at arc length s of a lateral path: contiguous segments (s0, s1, d0, d1),
    each a quintic from offset d0 at s0 to d1 at s1 with zero slope and bend at both ends (so the
    steering never has to jump), the offset held between and beyond them."""
    d = path[0][2]
    for s0, s1, d0, d1 in path:
        if s < s0:
            return d, 0.0, 0.0
        if s < s1:
            span, delta = s1 - s0, d1 - d0
            u = (s - s0) / span
            return (
                d0 + delta * u**3 * (10.0 - 15.0 * u + 6.0 * u * u),
                delta * 30.0 * u * u * (1.0 - u) ** 2 / span,
                delta * 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / span**2,
            )
        d = d1
    return d, 0.0, 0.0
