"""The privileged MLP's scenario state, its edge over the ego-status MLP where the state decides the
future, and metrics per scenario family."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapely.geometry import box

from dawn_model.eval.baselines import EgoStatusMLP
from dawn_model.eval.families import L2_3S, family_groups, information_gap, l2_at, per_family
from dawn_model.eval.privileged import SCENARIO_FEATURES, PrivilegedMLP, scenario_state
from dawn_model.eval.report import write_report
from dawn_model.eval.scenes import Boxes, Scene, _light_ages

DT = 0.5
EGO_LANE = box(-100, -1.75, 250, 1.75)
OTHER_LANE = box(-100, 1.75, 250, 5.25)
F = {name: i for i, name in enumerate(SCENARIO_FEATURES)}


def scene(speed: float, rows=(), lights=None, family=None, future_speed=None, wid="log/00003") -> Scene:
    """Straight road along x; the ego drives at `speed` and, in the future, at `future_speed`."""
    v_f = speed if future_speed is None else future_speed
    boxes = Boxes(
        np.array([r[0] for r in rows], dtype=object),
        np.array([r[1] for r in rows], dtype=object),
        np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 7),
    )
    return Scene(
        window_id=wid,
        log_id=wid.split("/")[0],
        anchor_frame=3,
        dt=DT,
        history=np.array([[speed * DT * (k - 3), 0.0, 0.0] for k in range(4)]),
        future=np.array([[v_f * DT * k, 0.0, 0.0] for k in range(1, 9)]),
        velocity=np.array([speed, 0.0]),
        acceleration=np.zeros(2),
        yaw_rate=0.0,
        command=1,
        agents=[boxes] * 9,
        maps={"lane": [EGO_LANE, OTHER_LANE]},
        route=np.zeros((1, 3)),
        speeds=np.full(12, speed),
        family=family,
        lights=np.empty((0, 5)) if lights is None else np.asarray(lights, dtype=np.float64),
    )


def test_scenario_state_reads_lights_pedestrians_and_vehicles_on_the_path():
    rows = [
        ("p", "pedestrian", (30.0, -4.0, 1.57, 0.5, 0.6, 0.0, 1.4)),
        ("s", "vehicle.car", (45.0, 0.2, 0.0, 4.5, 1.9, 0.0, 0.0)),  # stopped in the ego lane
        ("o", "vehicle.car", (20.0, 3.5, 3.14, 4.5, 1.9, -8.0, 0.0)),  # oncoming, in the other lane
        ("j", "vehicle.car", (25.0, -3.0, 0.3, 4.5, 1.9, 3.0, 1.0)),  # pulling out of the shoulder
        ("b", "vehicle.car", (-10.0, 0.0, 0.0, 4.5, 1.9, 0.0, 0.0)),  # behind: ignored
    ]
    f = scenario_state(scene(8.0, rows, lights=[[55.0, -1.7, 1.0, 0.0, 0.0], [-5.0, -1.7, 0.0, 0.0, 1.0]]))
    assert f[F["light_present"]] == 1 and f[F["light_red"]] == 1 and f[F["light_distance"]] == 55.0
    assert f[F["light_amber"]] == 0 and f[F["light_flashing"]] == 0  # the amber light is behind
    flashing = scenario_state(scene(8.0, lights=[[40.0, -1.7, 0.0, 1.0, 0.0], [90.0, -1.7, 0.0, 0.0, 1.0]]))
    assert flashing[F["light_flashing"]] == 1 and flashing[F["light_amber"]] == 0
    assert flashing[F["light_red"]] == 0 and flashing[F["light_distance"]] == 40.0
    assert f[F["pedestrian_present"]] == 1 and f[F["pedestrian_distance"]] == 30.0
    assert f[F["pedestrian_lateral"]] == -4.0 and f[F["pedestrian_lateral_speed"]] == pytest.approx(1.4)
    # out of the path (2.9 m left of the ego's line) at 1.4 m/s: 6.9 m to walk
    assert f[F["pedestrian_clear_time"]] == pytest.approx(6.9 / 1.4)
    assert f[F["stopped_present"]] == 1 and f[F["stopped_distance"]] == 45.0
    moving = scenario_state(scene(8.0, [("m", "vehicle.car", (30.0, 0.0, 0.0, 4.5, 1.9, 6.0, 0.0))]))
    assert moving[F["stopped_present"]] == 0  # a car driving ahead in the lane is not stopped
    other_lane = scenario_state(scene(8.0, [("q", "vehicle.car", (30.0, 3.5, 0.0, 4.5, 1.9, 0.0, 0.0))]))
    assert other_lane[F["stopped_present"]] == 0
    empty = scenario_state(scene(8.0))
    assert empty[F["light_present"]] == 0 and empty[F["stopped_present"]] == 0
    assert empty[F["light_distance"]] == empty[F["stopped_distance"]] == 100.0


def test_only_pedestrians_on_the_path_or_walking_into_it_count():
    crossed = ("a", "human.pedestrian.adult", (12.0, 4.0, 1.57, 0.5, 0.6, 0.0, 1.4))  # walks away
    beside = ("b", "human.pedestrian.adult", (15.0, -6.0, 0.0, 0.5, 0.6, 0.0, 0.0))  # stands on the verge
    crossing = ("c", "human.pedestrian.adult", (14.0, 0.5, 1.57, 0.5, 0.6, 0.0, 1.2))
    f = scenario_state(scene(8.0, [crossed, beside, crossing]))
    assert f[F["pedestrian_present"]] == 1 and f[F["pedestrian_distance"]] == 14.0
    assert f[F["pedestrian_clear_time"]] == pytest.approx((2.9 - 0.5) / 1.2)
    none = scenario_state(scene(8.0, [crossed, beside]))
    assert none[F["pedestrian_present"]] == 0 and none[F["pedestrian_distance"]] == 100.0
    # one standing in the path holds the ego for as long as the feature tells
    standing = ("d", "pedestrian", (20.0, -1.0, 0.0, 0.5, 0.6, 0.0, 0.0))
    g = scenario_state(scene(8.0, [crossing, standing]))
    assert g[F["pedestrian_distance"]] == 14.0 and g[F["pedestrian_clear_time"]] == 10.0
    # from the far side, walking towards the ego's line
    left = ("e", "pedestrian", (9.0, 7.0, -1.57, 0.5, 0.6, 0.0, -1.0))
    h = scenario_state(scene(8.0, [left]))
    assert h[F["pedestrian_distance"]] == 9.0 and h[F["pedestrian_clear_time"]] == pytest.approx(9.9)


def _light(lid: str, red: bool, phase: str | None) -> dict:
    return {"id": lid, "red": red, "stop_x": 10.0, "stop_y": 0.0, "phase": phase}


def test_light_ages_count_the_frames_a_state_has_lasted_and_read_no_later_frame():
    g, f, a, r = (False, "green"), (False, "flashing"), (False, "amber"), (True, "red")
    states = [g, g, f, f, f, a, r, r]
    frames = [
        [_light("L", *st), _light("M", True, None)] if k != 4 else [_light("L", *st)]
        for k, st in enumerate(states)
    ]
    ages = _light_ages(frames, 0.5)
    assert [d["L"] for d in ages] == [0.0, 0.5, 0.0, 0.5, 1.0, 0.0, 0.0, 0.5]
    # M is missing at frame 4: its count starts again when it comes back
    assert [d.get("M") for d in ages] == [0.0, 0.5, 1.0, 1.5, None, 0.0, 0.5, 1.0]
    for k in range(len(frames)):  # the log cut after frame k gives frame k the same ages
        assert _light_ages(frames[: k + 1], 0.5)[k] == ages[k]
    assert _light_ages(None, 0.5) == [] and _light_ages([None, []], 0.5) == [{}, {}]


def test_the_light_phase_time_is_the_nearest_light_aheads():
    s = scene(
        8.0, lights=[[-5.0, -1.7, 1.0, 0.0, 0.0], [40.0, -1.7, 0.0, 1.0, 0.0], [70.0, -1.7, 1.0, 0.0, 0.0]]
    )
    s.light_ages = np.array([9.0, 1.5, 4.0])
    f = scenario_state(s)
    assert f[F["light_distance"]] == 40.0 and f[F["light_phase_time"]] == 1.5
    s.light_ages = np.array([9.0, 40.0, 4.0])
    assert scenario_state(s)[F["light_phase_time"]] == 15.0  # capped
    s.light_ages = np.empty(0)  # a scene built without ages reads 0
    assert scenario_state(s)[F["light_phase_time"]] == 0.0


def _light_scenes(n: int, seed: int) -> list[Scene]:
    """Same ego status everywhere; the ego stops (speed 0) when a light 30 m ahead is red, else goes on."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        red = bool(rng.random() < 0.5)
        v = float(rng.uniform(7.0, 9.0))
        out.append(
            scene(
                v,
                lights=[[30.0, -1.7, float(red), 0.0, 0.0]],
                future_speed=0.0 if red else v,
                wid=f"l{i}/00003",
            )
        )
    return out


def test_the_privileged_mlp_knows_what_the_ego_status_cannot():
    train, test = _light_scenes(300, 0), _light_scenes(100, 1)
    ego = EgoStatusMLP(8, history=4, hidden=64)
    ego.fit(train, epochs=150)
    privileged = PrivilegedMLP(8, history=4, hidden=64)
    privileged.fit(train, epochs=150)
    e, p = l2_at(ego.predict(test), test), l2_at(privileged.predict(test), test)
    # the ego-status MLP can only hedge between stopping and going (about half the 3 s distance)
    assert e > 5.0 and p < 0.3 * e


def test_privileged_mlp_save_load(tmp_path):
    train = _light_scenes(20, 0)
    m = PrivilegedMLP(8, history=4, hidden=16)
    m.fit(train, epochs=3)
    m.save(tmp_path / "p.safetensors")
    back = PrivilegedMLP.load(tmp_path / "p.safetensors")
    np.testing.assert_allclose(back.predict(train), m.predict(train))


def test_metrics_per_family_and_the_gap(tmp_path):
    scenes = [
        scene(8.0, family=f, wid=f"{f}{i}/00003") for i, f in enumerate(["light", "bend", "light", None])
    ]
    truth = np.stack([s.future for s in scenes])
    plans = {"Ego-status MLP": truth + [2.0, 0.0, 0.0], "Privileged MLP": truth + [0.5, 0.0, 0.0]}
    assert family_groups(scenes) == {"bend": [1], "light": [0, 2]}
    assert l2_at(plans["Ego-status MLP"], scenes) == pytest.approx(2.0)
    rows = per_family(lambda p, s: {name: {"n": float(len(s))} for name in p}, plans, scenes)
    assert rows["light"]["Privileged MLP"] == {"windows": 2.0, L2_3S: pytest.approx(0.5), "n": 2.0}
    gaps = information_gap(rows, "Ego-status MLP", "Privileged MLP")
    assert gaps["light"] == pytest.approx(0.75)
    json_path, md_path = write_report(
        {"Ego-status MLP": {"x": 1.0}}, tmp_path / "r", sections={"light windows": rows["light"]}
    )
    assert json.loads(json_path.read_text())["sections"]["light windows"]["Privileged MLP"]["windows"] == 2.0
    assert "## light windows" in md_path.read_text()


def test_the_eval_report_sections_per_family_and_the_gap_note():
    from dawn_model.cli import _family_sections

    scenes = [
        scene(8.0, family=f, wid=f"{f}{i}/00003")
        for i, f in enumerate(["light", "light", "stopped", "straight"])
    ]
    truth = np.stack([s.future for s in scenes])
    plans = {"Ego-status MLP": truth + [2.0, 0.0, 0.0], "Privileged MLP": truth + [1.0, 0.0, 0.0]}
    options = {"collision": ["geometric"], "partial_futures": "drop"}
    sections, note = _family_sections("nuscenes", plans, scenes, options)
    assert list(sections) == ["straight windows", "light windows", "stopped windows"]
    light = sections["light windows"]
    assert light["Privileged MLP"][L2_3S] == pytest.approx(1.0) and light["Ego-status MLP"]["windows"] == 2.0
    assert light["Ego-status MLP"]["uniad/L2@3s"] == pytest.approx(2.0)
    assert "light 50 %" in note and "stopped 50 %" in note


def test_family_selection_keeps_only_that_familys_anchors(tmp_path):
    from dawn_data.convert import ConvertOptions, convert
    from dawn_data.dataset import Dataset
    from dawn_data.synth import get_writer
    from dawn_data.windows import build_index, find_windows
    from dawn_model.evaluate import _family_windows

    get_writer("navsim")(tmp_path / "src", logs=2, seconds=16.0, seed=0, scenarios="light")
    convert("navsim", tmp_path / "src", tmp_path / "ds", options=ConvertOptions(width=64, height=32))
    ds = Dataset(tmp_path / "ds")
    build_index(ds, 4, 12, 1)
    windows, _ = find_windows(ds, 4, 12)
    light = _family_windows(ds, windows, "light")
    frames = ds.scan_frames().select("log_id", "frame_index", "scenario").collect()
    family = {(r["log_id"], r["frame_index"]): r["scenario"] for r in frames.iter_rows(named=True)}
    anchors = list(zip(windows["log_id"].to_list(), windows["anchor_frame"].to_list()))
    expected = [a for a in anchors if family[a] == "light"]
    assert 0 < len(expected) < len(anchors)
    assert list(zip(light["log_id"].to_list(), light["anchor_frame"].to_list())) == sorted(expected)
