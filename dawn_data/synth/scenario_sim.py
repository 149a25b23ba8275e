"""Stepping a log's scenario (dawn_data.synth.scenarios) together with the ego.

`ScenarioRunner.step` is called once per fine simulation step before the ego's: it moves the
scenario's actors (pedestrians, the cut-in car), tells the ego what it must stop for (virtual
stationary or moving obstacles for its car-following law) and, for an overtake, hands it a
lateral path through the oncoming lane. Afterwards `tracks` turns the recorded actor motion into
the log's tracks and `families` labels every log step.
"""

from __future__ import annotations

import math

import numpy as np

from dawn_data.geometry import causal_derivative
from dawn_data.synth.scenarios import (
    CROSSING_WIDTH,
    FAMILY_RANGE_M,
    OVERTAKE_SPEED,
    PEDESTRIAN_CATEGORY,
    PEDESTRIAN_SIZE,
    STANDOFF_M,
    STOP_COMFORT,
    STOP_HARD,
    ScenarioPlan,
    blinking,
    smoothstep,
)
from dawn_data.synth.world import EGO_LENGTH, EGO_REAR_AXLE, MAX_RADIUS, Road, Track


def _can_stop(v: float, dist: float, decel: float) -> bool:
    return v * v / (2.0 * max(dist, 0.1)) <= decel


def _time_to_cover(distance: float, v: float, accel: float, cap: float) -> float:
    """Seconds to drive `distance` m from speed v, accelerating at `accel` up to `cap` m/s."""
    v = min(v, cap)
    t_up = (cap - v) / accel
    d_up = 0.5 * (v + cap) * t_up
    if d_up >= distance:
        return (-v + math.sqrt(v * v + 2.0 * accel * distance)) / accel
    return t_up + (distance - d_up) / cap


class ScenarioRunner:
    def __init__(self, plan: ScenarioPlan, road: Road, n_fine: int, dt: float, sub: int) -> None:
        self.plan, self.road, self.dt, self.sub = plan, road, dt, sub
        self.lane_width = road.lane_width
        self.light_go: dict[tuple[int, int], bool] = {}  # (signal, cycle) -> the ego goes through
        self.ped_trigger = [math.nan] * len(plan.crossings)
        self.yield_ = [None] * len(plan.crossings)  # None undecided, True yields, False goes
        self.walker_d = [np.full((n_fine, len(c.walkers)), np.nan) for c in plan.crossings]
        # per crossing: where its pedestrians wait, and how soon the first of them steps out
        self.walker_d0 = [np.array([w["d0"] for w in c.walkers]) for c in plan.crossings]
        self.first_delay = [min((w["delay"] for w in c.walkers), default=0.0) for c in plan.crossings]
        self.overtake = ["behind"] * len(plan.stopped)  # behind -> overtaking -> done
        self.noticed = [math.nan] * len(plan.stopped)  # when the ego's driver first saw it close
        self.cut_trigger = [math.nan] * len(plan.cutins)
        self.cut_s = [np.full(n_fine, c.s) for c in plan.cutins]
        self.cut_d = [np.full(n_fine, c.d_park) for c in plan.cutins]
        self.cut_state = [{"s": c.s, "v": 0.0, "t_go": math.nan, "t_cancel": math.nan} for c in plan.cutins]
        self.ego_s = np.full(n_fine, np.nan)
        self.lag = int(round(plan.reaction / dt))  # the driver's reaction time in fine steps

    # -----------------------------------------------------------------------------------------

    def step(self, f: int, t: float, ego, onc_s: np.ndarray, onc_len: np.ndarray, onc_v: np.ndarray):
        """Advance the actors to fine step f (time t) and return the ego's obstacles [(gap, speed)]."""
        self.ego_s[f] = ego.s
        front = ego.s + EGO_LENGTH / 2
        obstacles: list[tuple[float, float]] = []
        # the driver acts on what the scenario showed one reaction time ago (fine step f_seen)
        seen = t - self.plan.reaction
        f_seen = max(0, f - self.lag)
        for k, sig in enumerate(self.plan.signals):
            dist = sig.s_line - front
            if dist < -0.5 or dist > 150.0:
                continue
            state, cycle = sig.state(seen)
            if state == "green":
                continue
            key = (k, cycle)
            if key not in self.light_go:
                limit = STOP_HARD if state == "red" else STOP_COMFORT
                self.light_go[key] = not _can_stop(ego.v, dist - 0.5, limit)
            if not self.light_go[key]:
                obstacles.append((dist - 1.0, 0.0))
        for k, cr in enumerate(self.plan.crossings):
            self._walk(k, f, t, front, ego.v)
            near_edge = cr.s - CROSSING_WIDTH / 2 - front
            d = self.walker_d[k][f_seen]
            # once one has been seen stepping out, until all are seen out of the ego's half of the road
            stepped = bool(np.any(d > self.walker_d0[k]))
            relevant = stepped and bool(np.any(d < 1.0))
            if near_edge < 0.0 or not relevant:
                continue
            if self.yield_[k] is None:
                self.yield_[k] = _can_stop(ego.v, near_edge - 1.0, STOP_HARD)
            if self.yield_[k]:
                obstacles.append((near_edge - 1.0, 0.0))
        for k, car in enumerate(self.plan.stopped):
            obstacles.extend(self._stopped(k, car, t, ego, front, onc_s, onc_len, onc_v))
        for k in range(len(self.plan.cutins)):
            gap = self._cut_in(k, f, t, seen, front, ego.v)
            if gap is not None:
                obstacles.append(gap)
        return obstacles

    def _walk(self, k: int, f: int, t: float, front: float, v: float) -> None:
        cr = self.plan.crossings[k]
        near_edge = cr.s - CROSSING_WIDTH / 2 - front
        if not np.isfinite(self.ped_trigger[k]) and near_edge <= cr.trigger:
            # they step out only in front of a car that can still stop comfortably once its driver
            # has seen them; otherwise they wait until it has gone by
            room = near_edge - 1.0 - v * (self.first_delay[k] + self.plan.reaction)
            if _can_stop(v, room, STOP_COMFORT) or front - EGO_LENGTH > cr.s + CROSSING_WIDTH / 2:
                self.ped_trigger[k] = t
        far = self.road.half_width + 1.0
        for j, w in enumerate(cr.walkers):
            walked = (
                0.0
                if not np.isfinite(self.ped_trigger[k])
                else max(0.0, t - self.ped_trigger[k] - w["delay"])
            )
            self.walker_d[k][f, j] = min(w["d0"] + w["speed"] * walked, far)

    def _stopped(self, k, car, t, ego, front, onc_s, onc_len, onc_v) -> list[tuple[float, float]]:
        length = car.size[0]
        gap_front = car.s - length / 2 - front
        if not np.isfinite(self.noticed[k]) and gap_front <= car.notice:
            self.noticed[k] = t
        if not np.isfinite(self.noticed[k]) or t < self.noticed[k] + self.plan.reaction:
            return []  # not yet taken in
        if self.overtake[k] == "overtaking":
            if ego.s_rear > ego.offset_path[-1][1]:
                self.overtake[k], ego.offset_path, ego.v_cap = "done", None, math.inf
            return []
        if self.overtake[k] == "done" or gap_front < -length or gap_front > 150.0:
            return []
        # the swing out takes this much road; the ego is beside the car's rear 60 % of the way
        swing = float(np.clip(2.0 * ego.v, 18.0, 36.0))
        if (
            gap_front <= 50.0
            and gap_front >= 0.6 * swing - 0.5
            and self._oncoming_clear(car, ego, onc_s, onc_len, onc_v)
        ):
            s0 = ego.s_rear
            back = car.s + length / 2 + 3.0 + EGO_REAR_AXLE
            d_own, d_other = -self.lane_width / 2, self.lane_width / 2
            ego.offset_path = [(s0, s0 + swing, ego.d_rear, d_other), (back, back + 24.0, d_other, d_own)]
            ego.v_cap = OVERTAKE_SPEED
            self.overtake[k] = "overtaking"
            return []
        # wait STANDOFF_M behind it: the car-following law keeps its own minimum gap s0 on top
        return [(gap_front - STANDOFF_M + ego.idm_s0, 0.0)]

    def _oncoming_clear(self, car, ego, onc_s, onc_len, onc_v) -> bool:
        """No oncoming vehicle reaches the stretch the overtake uses before the ego is back in lane."""
        zone_end = car.s + car.size[0] / 2 + 30.0
        distance = zone_end - ego.s
        need = _time_to_cover(distance, ego.v, ego.idm_a, OVERTAKE_SPEED) + 2.0
        behind = onc_s + onc_len / 2 < ego.s - EGO_LENGTH
        far = onc_s - onc_len / 2 - onc_v * need > zone_end + 10.0
        return bool(np.all(behind | far))

    def _cut_in(
        self, k: int, f: int, t: float, seen: float, front: float, ego_v: float
    ) -> tuple[float, float] | None:
        car, st = self.plan.cutins[k], self.cut_state[k]
        length = car.size[0]
        gap = car.s - length / 2 - front
        if not np.isfinite(self.cut_trigger[k]) and gap <= car.trigger:
            self.cut_trigger[k] = t
        if (
            np.isfinite(self.cut_trigger[k])
            and not np.isfinite(st["t_go"])
            and t >= self.cut_trigger[k] + car.wait
        ):
            # it pulls out once it has indicated long enough, if the ego leaves it room to (the ego
            # keeps its speed for a reaction time before it answers)
            if gap >= 10.0 + ego_v * (1.0 + self.plan.reaction):
                st["t_go"] = t
            elif gap < 0.0 and not np.isfinite(st["t_cancel"]):
                st["t_cancel"] = t
        moving = np.isfinite(st["t_go"]) and t >= st["t_go"]
        self.cut_s[k][f] = st["s"]
        if moving:
            u = (t - st["t_go"]) / car.lateral_s
            self.cut_d[k][f] = car.d_park + (-self.lane_width / 2 - car.d_park) * float(smoothstep(u))
            st["v"] = min(car.speed, st["v"] + car.accel * self.dt)
            st["s"] += st["v"] * self.dt
            if seen >= st["t_go"]:  # the ego has taken in that it moves
                return (self.cut_s[k][f] - length / 2 - front, st["v"])
        return None

    # -----------------------------------------------------------------------------------------

    def tracks(self, sample: np.ndarray, hz: float, new_id, states_from, brake_from, paint) -> list[Track]:
        """The scenario's actors as tracks (N samples): pedestrians, stopped and cut-in cars."""
        road, n = self.road, len(sample)
        t = np.arange(n) / hz
        out: list[Track] = []
        for k, cr in enumerate(self.plan.crossings):
            for j, w in enumerate(cr.walkers):
                s = np.full(len(self.ego_s), cr.s + w["ds"])
                d = self.walker_d[k][:, j]
                xy = road.point(s, d)
                yaw = road.heading_at(s) + np.pi / 2  # facing across the road, to the left
                states = states_from(np.concatenate([xy, yaw[:, None]], -1))
                out.append(
                    Track(
                        new_id(), PEDESTRIAN_CATEGORY, "pedestrian", *PEDESTRIAN_SIZE, states, None, paint()
                    )
                )
        for car in self.plan.stopped:
            xy = road.point(car.s, car.d)
            yaw = float(road.heading_at(car.s))
            states = np.tile([xy[0], xy[1], math.atan2(math.sin(yaw), math.cos(yaw)), 0.0, 0.0], (n, 1))
            lit = blinking(t, car.blink_phase)
            out.append(
                Track(
                    new_id(),
                    "vehicle.car",
                    "stopped",
                    *car.size,
                    states,
                    np.zeros(n, bool),
                    paint(),
                    blinker=lit,
                    indicator="hazard",
                )
            )
        for k, car in enumerate(self.plan.cutins):
            s, d = self.cut_s[k], self.cut_d[k]
            xy = road.point(s, d)
            # rates from the past only (the first fine step, parked, has none): the heading at t must
            # not turn towards the lane before the car moves
            t_fine = (np.arange(len(s)) - self.sub) * self.dt
            ds, dd = np.nan_to_num(causal_derivative(t_fine, np.stack([s, d], -1))).T
            yaw = road.heading_at(s) + np.arctan2(dd, np.maximum(ds, 1e-3))
            states = states_from(np.concatenate([xy, yaw[:, None]], -1))
            merged = t_fine >= self.cut_state[k]["t_go"] + car.lateral_s
            indicating = np.isfinite(self.cut_trigger[k]) & (t_fine >= self.cut_trigger[k]) & ~merged
            if np.isfinite(self.cut_state[k]["t_cancel"]):  # the ego went by first: it gives up
                indicating &= t_fine < self.cut_state[k]["t_cancel"]
            lit = (blinking(t_fine, car.blink_phase) & indicating)[sample]
            moved = (t_fine >= self.cut_state[k]["t_go"])[sample]
            brake = brake_from(ds) & moved
            out.append(
                Track(
                    new_id(),
                    "vehicle.car",
                    "cutin",
                    *car.size,
                    states,
                    brake,
                    paint(),
                    blinker=lit,
                    indicator="left",
                )
            )
        return out

    def signal_states(self, hz: float, n: int) -> None:
        t = np.arange(n) / hz
        for sig in self.plan.signals:
            sig.states = np.array([sig.state(float(x))[0] for x in t], dtype=object)
            sig.lamps = np.array([sig.lamp(float(x)) for x in t], dtype=object)

    def families(self, sample: np.ndarray) -> np.ndarray:
        """(N,) the family in play at every log step (see dawn_data.synth.scenarios)."""
        road, plan = self.road, self.plan
        s_ego = self.ego_s[sample]
        t_fine = (np.arange(len(self.ego_s)) - self.sub) * self.dt
        out = np.empty(len(sample), dtype=object)
        for i, s in enumerate(s_ego):
            front, rear = s + EGO_LENGTH / 2, s - EGO_LENGTH / 2
            label = None
            if any(0.0 <= g.s_line - front <= FAMILY_RANGE_M for g in plan.signals):
                label = "light"
            elif any(
                c.s + CROSSING_WIDTH / 2 >= front and c.s - CROSSING_WIDTH / 2 - front <= FAMILY_RANGE_M
                for c in plan.crossings
            ):
                label = "pedestrian"
            elif any(
                c.s + c.size[0] / 2 >= rear and c.s - c.size[0] / 2 - front <= FAMILY_RANGE_M
                for c in plan.stopped
            ):
                label = "stopped"
            else:
                for k, c in enumerate(plan.cutins):
                    t_go = self.cut_state[k]["t_go"]
                    settled = np.isfinite(t_go) and t_fine[sample[i]] > t_go + c.lateral_s + 1.0
                    car_s = self.cut_s[k][sample[i]]
                    if (
                        not settled
                        and car_s - c.size[0] / 2 - front <= FAMILY_RANGE_M
                        and car_s + c.size[0] / 2 >= rear
                    ):
                        label = "cutin"
            if label is None:
                ahead = np.arange(s, min(s + FAMILY_RANGE_M, road.length), road.ds)
                bends = len(ahead) and np.max(np.abs(road.curvature_at(ahead))) >= 1.0 / MAX_RADIUS
                label = "bend" if bends else "straight"
            out[i] = label
        return out
