"""Baselines, evaluation scenes from a real (synthetic) dataset, and the results report.

Constant velocity must be exact on constant-turn-rate paths; the ego-status MLP must fit a small
synthetic dataset's training windows better than constant velocity; scenes must agree with the
frames table; both metrics must run on them; the report must round-trip.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from dawn_data.cli import app
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.targets import future_trajectory, poses_in_frame
from dawn_model.eval import baselines, nuscenes_metrics, pdms, report
from dawn_model.eval.scenes import load_scenes, stack_scenes


def arc_poses(v: float, w: float, beta: float, t: np.ndarray, x0=3.0, y0=-2.0, yaw0=0.7) -> np.ndarray:
    """Global poses (x, y, yaw) of a vehicle at speed v turning at w, moving at beta off its heading."""
    yaw = yaw0 + w * t
    if w == 0:
        x = x0 + v * t * np.cos(yaw0 + beta)
        y = y0 + v * t * np.sin(yaw0 + beta)
    else:
        x = x0 + v / w * (np.sin(yaw + beta) - np.sin(yaw0 + beta))
        y = y0 - v / w * (np.cos(yaw + beta) - np.cos(yaw0 + beta))
    return np.stack([x, y, yaw], axis=-1)


@pytest.mark.parametrize(
    "v, w, beta", [(8.0, 0.4, 0.0), (12.0, -0.25, 0.0), (6.0, 0.3, 0.05), (10.0, 0.0, 0.0)]
)
def test_constant_velocity_is_exact_on_a_constant_turn_rate_path(v, w, beta):
    t = np.arange(0, 9) * 0.5
    world = arc_poses(v, w, beta, t)
    truth = poses_in_frame(world[1:, 0], world[1:, 1], world[1:, 2], *world[0])  # anchor-frame future
    velocity = np.array([[v * np.cos(beta), v * np.sin(beta)]])
    got = baselines.constant_velocity(velocity, np.array([w]), 8)
    np.testing.assert_allclose(got[0], truth, atol=1e-9)


def test_constant_velocity_straight_and_standing():
    got = baselines.constant_velocity(np.array([[5.0, 0.0], [0.0, 0.0]]), np.array([0.0, 0.3]), 6)
    np.testing.assert_allclose(got[0, :, 0], 2.5 * np.arange(1, 7))
    np.testing.assert_allclose(got[0, :, 1:], 0.0)
    np.testing.assert_allclose(got[1, :, :2], 0.0)  # standing still, turning on the spot
    np.testing.assert_allclose(got[1, :, 2], 0.15 * np.arange(1, 7))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Dataset:
    """A small converted synthetic NAVSIM corpus: 3 logs of 12 s, 27 windows."""
    root = tmp_path_factory.mktemp("eval")
    runner = CliRunner()
    for args in (
        ["synth", "navsim", "--out", root / "raw", "--logs", 3, "--seconds", 12, "--seed", 5],
        ["convert", "navsim", "--src", root / "raw", "--out", root / "ds", "--workers", 1],
        ["index", root / "ds"],
    ):
        result = runner.invoke(app, [str(a) for a in args])
        assert result.exit_code == 0, result.output
    return Dataset(root / "ds")


@pytest.fixture(scope="module")
def scenes(dataset):
    return load_scenes(dataset)


def test_scenes_agree_with_the_frames_table(dataset, scenes):
    windows = dataset.windows()
    assert [s.window_id for s in scenes] == windows["window_id"].to_list()
    frames = dataset.frames().sort("log_id", "frame_index")
    for scene in scenes[::7]:
        log = frames.filter(frames["log_id"] == scene.log_id)
        ego = np.stack([log["ego_x"], log["ego_y"], log["ego_yaw"]], axis=1)
        np.testing.assert_allclose(scene.future, future_trajectory(ego, scene.anchor_frame, 12), atol=1e-9)
        np.testing.assert_allclose(scene.history[-1], 0.0, atol=1e-12)
        np.testing.assert_allclose(
            scene.velocity, [log["ego_vx"][scene.anchor_frame], log["ego_vy"][scene.anchor_frame]]
        )
        # the recorded ego stays on the road: its future positions lie in the drivable area
        road = shapely.union_all(scene.drivable_area)
        assert shapely.contains_xy(road, scene.future[:, 0], scene.future[:, 1]).all()
        # a box at the anchor, transformed back to the global frame, is where the frames table has it
        boxes = scene.agents[0]
        assert len(boxes) > 0
        x, y = boxes.box[0, 0], boxes.box[0, 1]
        ox, oy, oyaw = ego[scene.anchor_frame]
        gx, gy = ox + np.cos(oyaw) * x - np.sin(oyaw) * y, oy + np.sin(oyaw) * x + np.cos(oyaw) * y
        recorded = {a["track_id"]: a for a in log["agents"][scene.anchor_frame]}[boxes.track_id[0]]
        assert (gx, gy) == pytest.approx((recorded["x"], recorded["y"]), abs=1e-6)
    some = load_scenes(dataset, window_ids=[scenes[3].window_id])
    assert len(some) == 1 and some[0].window_id == scenes[3].window_id
    with pytest.raises(DawnDataError, match="unknown windows"):
        load_scenes(dataset, window_ids=["nope/00003"])


def test_mlp_fits_training_windows_better_than_constant_velocity(scenes):
    batch = stack_scenes(scenes)
    gt = batch.future[:, :8]
    mlp = baselines.EgoStatusMLP(num_poses=8)
    losses = mlp.fit(batch, epochs=300)
    assert losses[-1] < 0.2 * losses[0]
    l2_mlp = np.linalg.norm(mlp.predict(batch)[..., :2] - gt[..., :2], axis=-1).mean()
    l2_cv = np.linalg.norm(
        baselines.constant_velocity_scenes(batch, 8)[..., :2] - gt[..., :2], axis=-1
    ).mean()
    assert l2_mlp < 0.5 * l2_cv, (l2_mlp, l2_cv)


def test_mlp_save_and_load(scenes, tmp_path):
    mlp = baselines.EgoStatusMLP(num_poses=6, hidden=32, seed=3)
    mlp.fit(scenes, epochs=5)
    mlp.save(tmp_path / "mlp.safetensors")
    back = baselines.EgoStatusMLP.load(tmp_path / "mlp.safetensors")
    assert (back.num_poses, back.history, back.hidden, back.seed) == (6, 4, 32, 3)
    np.testing.assert_array_equal(back.predict(scenes), mlp.predict(scenes))
    assert [p.name for p in tmp_path.iterdir()] == ["mlp.safetensors"]


def test_baselines_through_both_metrics(scenes):
    part = scenes[::3]
    preds = baselines.baseline_predictions(scenes, part, num_poses=8, epochs=50)
    preds["recorded"] = np.stack([s.gt_trajectory(8) for s in part])
    nus = {name: nuscenes_metrics.evaluate_nuscenes(p[:, :6], part) for name, p in preds.items()}
    assert nus["recorded"]["uniad/L2@3s"] == 0.0 and nus["recorded"]["stp3/Col@avg"] == 0.0
    assert nus["constant velocity"]["uniad/L2@3s"] > 0.0
    assert nus["constant velocity"]["uniad/L2@3s"] >= nus["constant velocity"]["stp3/L2@3s"]
    pd = pdms.evaluate_pdms(preds, part)
    for name in preds:
        assert set(pd[name]) == {*pdms.METRICS, "scenes"} and 0.0 <= pd[name]["PDMS"] <= 100.0
    assert pd["recorded"]["DAC"] == 100.0 and pd["recorded"]["NC"] == 100.0


def test_report_writes_json_and_markdown(tmp_path):
    results = {
        "constant velocity": {"L2@1s": 0.51234, "Col@1s": 0.0, "PDMS": 70.0},
        "DAWN": {"L2@1s": 0.2, "PDMS": float("nan"), "note": "demo"},
    }
    jpath, mpath = report.write_report(
        results, tmp_path / "tables" / "navsim", title="Demo", notes=["synthetic"]
    )
    assert (jpath.name, mpath.name) == ("navsim.json", "navsim.md")
    payload = report.read_report(jpath)
    assert payload["columns"] == ["L2@1s", "Col@1s", "PDMS", "note"]
    assert payload["results"]["constant velocity"]["L2@1s"] == 0.51234
    assert math.isnan(payload["results"]["DAWN"]["PDMS"]) and payload["notes"] == ["synthetic"]
    lines = mpath.read_text().splitlines()
    assert lines[0] == "# Demo"
    assert lines[2] == "| method | L2@1s | Col@1s | PDMS | note |"
    assert lines[4] == "| constant velocity | 0.51 | 0.00 | 70.00 | - |"
    assert lines[5] == "| DAWN | 0.20 | - | nan | demo |"
    assert lines[-1] == "- synthetic"
    report.write_report({"a": {"x": 1.0}}, tmp_path / "tables" / "navsim.json")  # replaces both, atomically
    assert json.loads(jpath.read_text())["results"] == {"a": {"x": 1.0}}
    assert sorted(p.name for p in (tmp_path / "tables").iterdir()) == ["navsim.json", "navsim.md"]


def test_evaluation_baselines_average_the_plans_of_their_mlp_seeds(scenes):
    """`evaluate.baselines` with mlp_seeds = 2 is the mean of the MLPs trained with seeds 3 and 4,
    and differs from either alone (the seeds do train different networks)."""
    from types import SimpleNamespace

    from dawn_model.evaluate import METHOD_CV, METHOD_MLP, PROTOCOL_POSES
    from dawn_model.evaluate import baselines as evaluation_baselines

    data = SimpleNamespace(train_scenes=scenes, scenes=scenes[::4], dataset=None)
    out = evaluation_baselines(data, "navsim", epochs=20, seed=3, mlp_seeds=2)
    poses = PROTOCOL_POSES["navsim"]
    single = []
    for s in (3, 4):
        mlp = baselines.EgoStatusMLP(poses, history=len(scenes[0].history), seed=s)
        mlp.fit(scenes, epochs=20)
        single.append(mlp.predict(data.scenes))
    np.testing.assert_allclose(out[METHOD_MLP], (single[0] + single[1]) / 2, rtol=1e-6, atol=1e-6)
    assert np.abs(single[0] - single[1]).max() > 1e-3
    np.testing.assert_array_equal(out[METHOD_CV], baselines.constant_velocity_scenes(data.scenes, poses))
    with pytest.raises(ValueError, match="mlp_seeds"):
        evaluation_baselines(data, "navsim", epochs=1, mlp_seeds=0)
