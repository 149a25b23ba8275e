"""Scenario families of the synthetic world: they happen, they are reproducible, they are off by
default (the plain world is bit-for-bit what it was), and every format writes and converts them."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from dawn_data.dataset import Dataset
from dawn_data.synth import get_writer, render
from dawn_data.synth.scenarios import (
    CROSSING_WIDTH,
    FAMILIES,
    FLASH_S,
    STOP_COMFORT,
    WINDOW_FAMILIES,
    Signal,
    parse_scenarios,
)
from dawn_data.synth.world import EGO_LENGTH, simulate_log
from tests.fixtures.data_cli import run

SECONDS = 20.0

# sha256 of simulate_log(seed, index, 12 s, 10 Hz): ego table, every track's id, category and
# states, and the 256x128 front image of the middle step, as the plain world wrote them before
# scenarios existed
PLAIN_WORLD = {
    (0, 0): "8e4ec9de30900179c86e80714af9112024d8ecd1f724d5bb35e3ed0be69f4e08",
    (0, 3): "5d4412fae19829aa025cb1b7e2136f591f19bbf104edae61345a93036971a59d",
    (7, 1): "611e95857d5810887bfb2d4a511d7fcf7e4498dae5e34a3a707c9535cca5b8a4",
}


def _digest(log) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(log.ego).tobytes())
    for tr in log.tracks:
        h.update(tr.track_id.encode())
        h.update(tr.category.encode())
        h.update(np.ascontiguousarray(tr.states).tobytes())
    h.update(render.render(log, log.n // 2, render.front_camera(256, 128)).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize(("seed", "index"), sorted(PLAIN_WORLD))
def test_without_scenarios_the_world_is_the_plain_one(seed, index):
    for scenarios in ((), "", None):
        log = simulate_log(seed, index, seconds=12.0, hz=10.0, scenarios=scenarios)
        assert _digest(log) == PLAIN_WORLD[(seed, index)]
        assert log.scenario is None and log.families is None and not log.signals


def test_parse_scenarios():
    assert parse_scenarios("cutin, light") == ("light", "cutin")
    assert parse_scenarios("all") == FAMILIES
    assert parse_scenarios("") == ()
    with pytest.raises(ValueError, match="zebra"):
        parse_scenarios("light,zebra")


def _logs(family: str, count: int = 30):
    logs = [simulate_log(5, i, SECONDS, 10.0, family) for i in range(count)]
    return [log for log in logs if log.scenario == family]


def _along(log, i: int) -> tuple[float, float]:
    return log.road.project(log.ego[i, :2])


def test_scenarios_are_reproducible_and_vary_with_the_index():
    a = simulate_log(3, 2, SECONDS, 10.0, "all")
    b = simulate_log(3, 2, SECONDS, 10.0, "all")
    assert _digest(a) == _digest(b) and list(a.families) == list(b.families)
    signals = [simulate_log(3, i, SECONDS, 10.0, "light").signals for i in range(6)]
    offsets = {round(s[0].offset, 6) for s in signals if s}
    assert len(offsets) >= 2  # light phases differ from log to log


def test_a_green_flashes_before_it_ends():
    sig = Signal(100.0, green=8.0, amber=3.0, red=6.0, offset=0.0)
    t = np.arange(0.0, 17.0, 0.5) + 0.25  # 2 Hz frames between the phase changes
    states = [sig.state(float(x))[0] for x in t]
    assert states == ["green"] * 10 + ["flashing"] * 6 + ["amber"] * 6 + ["red"] * 12
    assert FLASH_S == 3.0
    lamps = [sig.lamp(float(x)) for x in t]
    # steady green, then dark and lit in turn at 2 Hz: every pair of frames shows it blink
    assert lamps[:10] == ["green"] * 10 and lamps[10:16] == ["", "green"] * 3
    assert lamps[16:22] == ["amber"] * 6 and lamps[22:] == ["red"] * 12
    assert sig.state(17.1) == ("green", 1)  # the next cycle


def _lamp_pixels(img: np.ndarray) -> dict[str, int]:
    """Pixels of a lit lamp's colour (render.SIGNAL_LAMPS, hazed a little) in a rendered frame."""
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return {
        "green": int(((g > 170) & (r < 140) & (b < 170)).sum()),
        "red": int(((r > 170) & (g < 110)).sum()),
    }


def test_the_camera_shows_the_lamp_that_is_lit_and_a_flashing_green_blink():
    """At 256x128 and 20-50 m the lit lamp is in the image, and a flashing green's dark half has
    no lit green at all: what the image shows is the light's phase, frame by frame."""
    cam = render.front_camera(256, 128)
    seen = {"green": 0, "red": 0, "": 0}
    for log in _logs("light", 10):
        for sig in log.signals:
            for i in range(0, log.n, 5):
                dist = sig.s_line - (_along(log, i)[0] + EGO_LENGTH / 2)
                lamp = str(sig.lamps[i])
                if not 20.0 < dist < 50.0 or lamp not in seen:
                    continue
                pixels = _lamp_pixels(render.render(log, i, cam))
                if lamp == "":
                    assert pixels["green"] == 0, (log.index, i, pixels)
                else:
                    assert pixels[lamp] >= 5, (log.index, i, lamp, pixels)
                seen[lamp] += 1
    assert min(seen.values()) >= 3, seen


def test_the_lit_lamp_stays_in_view_from_60_m_out_to_the_stop_line():
    """An ego waiting at the line must see its light turn green: at 256x128 the lit lamp is in the
    front image at every distance from 60 m before the line to the line itself (a head over the
    line left the top of the image about 13 m before it). Traffic is taken out of the scene: a
    lead vehicle may hide the light, as it would on a real road."""
    cam = render.front_camera(256, 128)
    bands = {(0.0, 8.0): 0, (8.0, 15.0): 0, (15.0, 40.0): 0, (40.0, 60.0): 0}
    for log in _logs("light", 12):
        for sig in log.signals:
            for i in range(0, log.n, 3):
                dist = sig.s_line - (_along(log, i)[0] + EGO_LENGTH / 2)
                lamp = str(sig.lamps[i])
                band = next((b for b in bands if b[0] < dist <= b[1]), None)
                if band is None or lamp not in ("red", "green"):
                    continue
                pixels = _lamp_pixels(render.render(dataclasses.replace(log, tracks=[]), i, cam))
                assert pixels[lamp] >= 3, (log.index, i, round(dist, 1), lamp, pixels)
                bands[band] += 1
    assert min(bands.values()) >= 3, bands


def test_the_ego_stops_for_a_flashing_green_it_can_stop_for():
    """Once the driver has taken in a flashing green it stops if it can do so comfortably: it
    stays behind the line until the next green."""
    checked = 0
    for log in _logs("light", 30):
        t = np.arange(log.n) / log.hz
        for sig in log.signals:
            for i in range(1, log.n):
                if not (sig.states[i] == "flashing" and sig.states[i - 1] == "green"):
                    continue
                seen = i + int(math.ceil(log.reaction * log.hz))  # the driver has taken it in
                if seen >= log.n:
                    continue
                dist = sig.s_line - (_along(log, seen)[0] + EGO_LENGTH / 2)
                v = float(log.ego[seen, 4])
                if not (5.0 < dist < 140.0 and v > 3.0 and v * v / (2.0 * (dist - 1.0)) < 0.8 * STOP_COMFORT):
                    continue
                # the next steady green after this cycle's red
                red = next((j for j in range(i, log.n) if sig.states[j] == "red"), log.n)
                again = next((j for j in range(red, log.n) if sig.states[j] == "green"), log.n)
                for j in range(seen, again):
                    assert sig.s_line - (_along(log, j)[0] + EGO_LENGTH / 2) > 0.0, (log.index, t[j])
                if again < log.n:
                    assert log.ego[seen:again, 4].min() < 0.3  # it came to a stop
                checked += 1
    assert checked >= 3


def test_the_ego_stops_before_a_red_light_and_goes_on_green():
    stops, goes = 0, 0
    for log in _logs("light"):
        v = log.ego[:, 4]
        for sig in log.signals:
            for i in range(log.n):
                dist = sig.s_line - (_along(log, i)[0] + EGO_LENGTH / 2)
                if sig.states[i] == "red" and 0.0 < dist < 10.0 and v[i] < 0.3:
                    stops += 1
                    # it stays behind the line while red, then drives off once green
                    later = [j for j in range(i, log.n) if sig.states[j] == "green"]
                    red = i
                    while red < log.n and sig.states[red] == "red":  # this red phase
                        assert sig.s_line - (_along(log, red)[0] + EGO_LENGTH / 2) > 0
                        red += 1
                    # 2.5 s after the driver has taken in the green
                    off = later[0] + 25 + round(log.reaction * log.hz) if later else log.n
                    if off < log.n:
                        assert v[off] > 1.0
                        goes += 1
                    break
    assert stops >= 3 and goes >= 1


def test_the_ego_yields_to_pedestrians_on_the_crossing():
    waits = 0
    for log in _logs("pedestrian", 40):
        walkers = [t for t in log.tracks if t.role == "pedestrian"]
        assert walkers and all(t.category == "human.pedestrian.adult" for t in walkers)
        for i in range(log.n):
            s, _ = _along(log, i)
            on_ego_half = [
                t
                for t in walkers
                if -log.road.lane_width <= log.road.project(t.states[i, :2])[1] <= 0.0
                and abs(log.road.project(t.states[i, :2])[0] - s) < 40.0
            ]
            ahead = any(c.s - CROSSING_WIDTH / 2 - (s + EGO_LENGTH / 2) > 0 for c in log.crossings)
            if on_ego_half and ahead and log.ego[i, 4] < 1.5:
                waits += 1
                break
        for t in walkers:  # never runs one over
            gap = np.hypot(*(t.states[:, :2] - log.ego[:, :2]).T)
            assert gap.min() > EGO_LENGTH / 2
    assert waits >= 2


def test_the_ego_stops_behind_or_overtakes_a_stopped_car_with_hazard_lights():
    overtakes = stops = 0
    for log in _logs("stopped"):
        cars = [t for t in log.tracks if t.role == "stopped"]
        for car in cars:
            assert car.indicator == "hazard" and car.blinker.any() and not car.blinker.all()
            gap = np.hypot(*(car.states[:, :2] - log.ego[:, :2]).T)
            assert (
                gap.min() > (EGO_LENGTH + car.length) / 2 - 1.0
                or np.abs([_along(log, i)[1] for i in range(log.n)]).max() > 0
            )  # close only when beside it in the other lane
        lateral = np.array([_along(log, i)[1] for i in range(log.n)])
        overtakes += bool(lateral.max() > 0.5)
        stops += bool(log.ego[:, 4].min() < 0.3)
        for tr in log.tracks:  # no oncoming vehicle is hit while overtaking
            if tr.role == "oncoming":
                gap = np.hypot(*(tr.states[:, :2] - log.ego[:, :2]).T)
                assert np.nanmin(np.where(np.isfinite(gap), gap, np.inf)) > 2.5
    assert overtakes >= 1 and stops >= 1


def test_a_parked_car_pulls_out_and_the_ego_follows_it():
    seen = 0
    for log in _logs("cutin"):
        car = next(t for t in log.tracks if t.role == "cutin")
        d = np.array([log.road.project(car.states[i, :2])[1] for i in range(log.n)])
        if d[-1] - d[0] > 1.5:  # it moved into the lane during the log
            seen += 1
            assert car.blinker.any()
            gap = np.hypot(*(car.states[:, :2] - log.ego[:, :2]).T)
            assert gap.min() > (EGO_LENGTH + car.length) / 2
    assert seen >= 2


def test_a_cut_in_car_keeps_the_road_heading_until_it_moves():
    """Its heading comes from its past motion only: before its first move it points along the road,
    however soon after a sample it pulls out (a central difference would turn it one step early)."""
    checked = 0
    for log in _logs("cutin"):
        car = next(t for t in log.tracks if t.role == "cutin")
        moved = np.flatnonzero(np.hypot(*(car.states[:, :2] - car.states[0, :2]).T) > 1e-9)
        still = moved[0] if len(moved) else log.n
        s, _ = log.road.project(car.states[0, :2])
        along = math.remainder(car.states[0, 2] - float(log.road.heading_at(s)), 2 * math.pi)
        assert along == pytest.approx(0.0, abs=1e-3)  # parked along the road
        assert np.abs(car.states[:still, 2] - car.states[0, 2]).max() < 1e-8  # and so until it moves
        checked += still
    assert checked > 0


def test_every_step_has_a_family():
    for family in FAMILIES:
        for log in _logs(family, 10):
            assert set(log.families) <= set(WINDOW_FAMILIES) and family in set(log.families)


# ---------------------------------------------------------------------------------------------
# Every format, scenarios on: write, convert, validate


WRITE_ARGS = {
    "nuscenes": {"image_size": (320, 180)},
    "navsim": {},
    "covla": {"image_size": (192, 120)},
    "drivingdojo": {"image_size": (160, 96)},
    "mcap": {"image_size": (96, 54)},
}


@pytest.mark.parametrize("source", sorted(WRITE_ARGS))
def test_each_format_round_trips_with_scenarios(source, tmp_path):
    src = tmp_path / "src"
    # log 0 has lights, log 1 a zebra crossing
    get_writer(source)(src, logs=2, seconds=8.0, seed=13, scenarios="all", **WRITE_ARGS[source])
    out = tmp_path / "out"
    code, text = run("convert", source, "--src", src, "--out", out)
    assert code == 0, text
    code, text = run("validate", out)
    assert code == 0, text
    frames = pl.read_parquet(out / "data")
    if source == "navsim":
        assert set(frames["scenario"].drop_nulls()) <= set(WINDOW_FAMILIES)
        assert frames["scenario"].null_count() == 0
    if source == "navsim":  # the zebra crossing of the pedestrian log is a map polygon
        ds = Dataset(out)
        assert any(len(ds.map_polygons(log, "crosswalk")) for log in ds.log_ids)
    if source in ("navsim", "nuscenes"):
        categories = set(frames.explode("agents")["agents"].struct.field("category").drop_nulls())
        assert any("pedestrian" in c for c in categories), categories


def test_navsim_records_the_lights_and_families_of_the_world(tmp_path):
    seed = 2
    src = tmp_path / "src"
    get_writer("navsim")(src, logs=1, seconds=SECONDS, seed=seed, scenarios="light")
    out = tmp_path / "out"
    assert run("convert", "navsim", "--src", src, "--out", out)[0] == 0
    ds = Dataset(out)
    frames = ds.frames().sort("frame_index")
    log = simulate_log(seed, 0, SECONDS, 10.0, "light")
    assert log.scenario == "light" and log.signals
    lights = frames["traffic_lights"].to_list()
    for k, row in enumerate(lights):
        i = 5 * k  # 2 Hz frames of the 10 Hz simulation
        assert [x["red"] for x in row] == [s.states[i] == "red" for s in log.signals]
        assert [x["phase"] for x in row] == [s.states[i] for s in log.signals]
        for x, sig in zip(row, log.signals):
            stop = log.road.point(sig.s_line, -log.road.lane_width / 2)
            assert np.hypot(x["stop_x"] - stop[0], x["stop_y"] - stop[1]) < 1e-6
    assert frames["scenario"].to_list() == [str(f) for f in log.families[::5]]
    assert any(any(x["red"] for x in row) for row in lights)
    assert {x["phase"] for row in lights for x in row} == {"green", "flashing", "amber", "red"}


def test_cli_scenarios_option(tmp_path):
    code, text = run(
        "synth", "navsim", "--out", tmp_path / "a", "--logs", "1", "--seconds", "4", "--scenarios", "zebra"
    )
    assert code != 0 and "zebra" in text and not Path(tmp_path / "a").exists()


def test_official_devkit_loads_a_scenario_corpus(tmp_path):
    import subprocess
    import sys

    src = tmp_path / "nuscenes"
    get_writer("nuscenes")(src, logs=2, seconds=6.0, seed=13, scenarios="all", image_size=(320, 180))
    code = (
        f"from nuscenes.nuscenes import NuScenes; n = NuScenes('v1.0-mini', r'{src}', verbose=False); "
        "roots = sorted({a['category_name'].split('.')[0] for a in n.sample_annotation}); "
        "print(len(n.scene), len(n.sample), roots)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[:2] == ["2", "24"] and "'human'" in out.stdout


def _diverges(a, b) -> int | None:
    """The first log step where two runs' ego tables differ, None if they never do."""
    differ = np.flatnonzero(np.abs(a.ego - b.ego).max(axis=1) > 1e-9)
    return int(differ[0]) if len(differ) else None


def _cut_off(monkeypatch, family: str, indices: range, edit):
    """Each log of `indices` (all of `family`) beside the same log whose scenario plan `edit` changed
    (the event cut off): (log, the first step where their egos differ) for those that differ."""
    import dawn_data.synth.world as world

    real_plan = world.plan_scenarios

    def edited(*args, **kwargs):
        plan = real_plan(*args, **kwargs)
        edit(plan)
        return plan

    for index in indices:
        log = simulate_log(5, index, SECONDS, 10.0, "all")
        assert log.scenario == family
        with monkeypatch.context() as m:
            m.setattr(world, "plan_scenarios", edited)
            other = simulate_log(5, index, SECONDS, 10.0, "all")
        step = _diverges(log, other)
        if step is not None:
            yield log, step


def test_the_ego_reacts_to_a_light_change_only_after_its_reaction_time(monkeypatch):
    """Cut the event off: the same log with its lights held green drives exactly as the real one
    until one reaction time after the light first leaves green, so nothing in the ego's motion
    shows the change before the camera has shown it that long."""

    def always_green(plan) -> None:
        for sig in plan.signals:
            sig.green, sig.red = 1e9, 0.0

    checked = 0
    # light logs: family index mod 5 == 0; one that went through on green every time is not yielded
    for log, step in _cut_off(monkeypatch, "light", range(0, 200, 5), always_green):
        assert 0.8 <= log.reaction <= 1.5
        times = np.arange(-log.reaction, SECONDS, 0.01)
        first_change = min(
            (next((t for t in times if sig.state(t)[0] != "green"), math.inf) for sig in log.signals),
            default=math.inf,
        )
        if first_change < 0.0:  # not green when the log starts: the driver saw it before
            continue
        assert step / log.hz > first_change + log.reaction - 1e-6
        checked += 1
    assert checked >= 3


def test_the_ego_answers_a_stopped_car_only_a_reaction_time_after_it_comes_within_notice(monkeypatch):
    """The same log whose driver never takes its stopped car in drives exactly as the real one until
    one reaction time after the car first comes within its notice distance: before that, nothing in
    the ego's motion shows the car that the camera has shown from far away."""

    def unnoticed(plan) -> None:
        for car in plan.stopped:
            car.notice = -math.inf

    checked = 0
    for log, step in _cut_off(monkeypatch, "stopped", range(2, 60, 5), unnoticed):
        s_front = np.array([_along(log, i)[0] for i in range(log.n)]) + EGO_LENGTH / 2
        within = [np.flatnonzero(car.s - car.size[0] / 2 - s_front <= car.notice) for car in log.stopped]
        first = min(int(w[0]) for w in within if len(w))
        # the sample before the first one whose ego is within notice distance
        assert step / log.hz > (first - 1) / log.hz + log.reaction - 1e-6
        assert 40.0 < log.stopped[0].notice < 60.0
        checked += 1
    assert checked >= 5


def test_the_ego_yields_only_after_it_has_seen_a_pedestrian_step_out(monkeypatch):
    """The same log without pedestrians drives exactly as the real one until one reaction time after
    the first pedestrian leaves the verge (the trigger alone, unseen, changes nothing)."""

    def nobody(plan) -> None:
        for cr in plan.crossings:
            cr.walkers = []

    checked = 0
    for log, step in _cut_off(monkeypatch, "pedestrian", range(1, 60, 5), nobody):
        walkers = [t for t in log.tracks if t.role == "pedestrian"]
        lateral = np.array([[log.road.project(t.states[i, :2])[1] for i in range(log.n)] for t in walkers])
        moved = np.flatnonzero(np.abs(lateral - lateral[:, :1]).max(axis=0) > 1e-6)
        assert len(moved)
        # the sample before the first one that shows a pedestrian off the verge
        stepped_out = (moved[0] - 1) / log.hz
        assert step / log.hz > stepped_out + log.reaction - 1e-6
        checked += 1
    assert checked >= 3
