"""Official NAVSIM in one step: a DAWN checkpoint -> DawnNavsimAgent -> the submission file NAVSIM v1.1's
run_pdm_score_from_submission reads, against the stand-in of NAVSIM's classes in
tests/fixtures/navsim_standin."""

from __future__ import annotations

import importlib.util
import inspect
import pickle
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
import yaml
from typer.testing import CliRunner

from dawn_data.dataset import Dataset
from dawn_data.targets import window_targets
from dawn_model import navsim_agent
from dawn_model.cli import app
from dawn_model.config import load_pipeline
from dawn_model.dawn import DAWN
from dawn_model.navsim_submission import TEAM_FIELDS, agent_input, scene_anchors
from dawn_model.train.checkpoint import write_checkpoint

STANDIN = Path(__file__).resolve().parents[1] / "fixtures" / "navsim_standin"
runner = CliRunner()


def _forget_navsim() -> None:
    for name in [m for m in sys.modules if m.split(".")[0] in ("navsim", "nuplan")]:
        del sys.modules[name]
    navsim_agent._agent_class.cache_clear()


@pytest.fixture()
def navsim(monkeypatch):
    """The stand-in `navsim` and `nuplan` packages, importable for the test only."""
    if importlib.util.find_spec("navsim") is not None:
        pytest.skip("the real navsim package is installed")
    _forget_navsim()
    monkeypatch.syspath_prepend(str(STANDIN))
    import navsim.common.dataclasses as dc

    yield dc
    _forget_navsim()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A run folder with a final checkpoint of the demo architecture (random weights, seed 0)."""
    torch.manual_seed(0)
    run = tmp_path_factory.mktemp("navsim-run") / "run"
    write_checkpoint(run / "final", DAWN(load_pipeline("demo").model), {"stage": 4, "step": 0})
    return run


def test_submission_through_the_agent(navsim, checkpoint, small_navsim, tmp_path):
    out = tmp_path / "submission.pkl"
    args = ["navsim-submission", "--checkpoint", str(checkpoint), "--data", str(small_navsim)]
    args += ["--out", str(out), "--team-name", "DAWN toolkit", "--device", "cpu", "--rounds", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "wrote 21 predictions (NAVSIM v1.1 submission format)" in result.stdout

    with open(out, "rb") as f:
        submission = pickle.load(f)
    assert list(submission) == [*TEAM_FIELDS, "predictions"] and submission["team_name"] == "DAWN toolkit"
    # run_pdm_score_from_submission (v1.1): one prediction dict, looked up by every cached token
    outputs = submission["predictions"]
    assert len(outputs) == 1
    ds = Dataset(small_navsim)
    test_log = ds.logs.filter(pl.col("split") == "test")["log_id"].to_list()
    frames = ds.frames(log_id=test_log[0]).sort("frame_index")
    expected_tokens = frames["source_token"].to_list()[3:]  # every frame with 4 history frames
    assert sorted(outputs[0]) == sorted(expected_tokens)
    sampling = navsim.TrajectorySampling(time_horizon=4, interval_length=0.5)
    for trajectory in outputs[0].values():
        assert isinstance(trajectory, navsim.Trajectory)
        assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
        assert np.isfinite(trajectory.poses).all() and trajectory.trajectory_sampling == sampling

    # the agent's poses are the planner's on the same input
    from dawn_model.navsim_planner import DawnPlanner

    planner = DawnPlanner(checkpoint, device="cpu", rounds=1)
    anchor = 7
    images = ds.read_video(test_log[0], list(range(anchor - 3, anchor + 1)))
    inp = agent_input(navsim, frames, anchor, images)
    clip = navsim_agent.front_camera_clip(inp, planner.num_history, planner.image_size)
    status = navsim_agent.ego_status_input(inp)
    direct = planner(clip, status, status.command)
    np.testing.assert_allclose(outputs[0][frames["source_token"][anchor]].poses, direct, atol=1e-5)


def test_agent_input_is_shaped_like_navsims(navsim, checkpoint, small_navsim):
    ds = Dataset(small_navsim)
    log_id, anchor, token = scene_anchors(ds, ["train"])[5]
    frames = ds.frames(log_id=log_id).sort("frame_index")
    assert frames["source_token"][anchor] == token
    inp = agent_input(navsim, frames, anchor, ds.read_video(log_id, list(range(anchor - 3, anchor + 1))))
    assert len(inp.ego_statuses) == len(inp.cameras) == len(inp.lidars) == 4
    np.testing.assert_allclose(inp.ego_statuses[-1].ego_pose, 0.0, atol=1e-6)
    assert inp.ego_statuses[0].ego_pose.shape == (3,) and inp.ego_statuses[0].ego_velocity.shape == (2,)
    assert (
        inp.ego_statuses[-1].driving_command.tolist() == np.eye(4)[frames["driving_command"][anchor]].tolist()
    )
    assert inp.cameras[0].cam_f0.image.shape == (64, 128, 3) and inp.cameras[0].cam_b0.image is None

    # the planner's ego-status vector is training's for the same window (velocity, acceleration,
    # history poses; the yaw rate comes from NAVSIM's headings instead of the stored column)
    from dawn_model.navsim_planner import DawnPlanner

    planner = DawnPlanner(checkpoint, device="cpu")
    cond = planner.model.cfg.conditioning
    vector = planner.status_vector(navsim_agent.ego_status_input(inp))
    row = ds.windows(4, 12, 1).filter(pl.col("window_id") == f"{log_id}/{anchor:05d}")
    trained = window_targets(ds, row, cond.ego_features, 8, cond.history_poses).ego_status[0]
    keep = [i for i, name in enumerate(cond.ego_features) if name != "ego_yaw_rate"]
    keep += list(range(len(cond.ego_features), len(vector)))
    np.testing.assert_allclose(vector[keep], trained[keep], rtol=1e-4, atol=1e-4)


def test_token_list_restricts_and_unknown_tokens_fail(navsim, checkpoint, small_navsim, tmp_path):
    ds = Dataset(small_navsim)
    picked = [t for _, _, t in scene_anchors(ds, ["test"])][:3]
    tokens = tmp_path / "tokens.txt"
    tokens.write_text("# navtest subset\n" + "\n".join(picked) + "\n", encoding="utf-8")
    out = tmp_path / "sub.pkl"
    base = [
        "navsim-submission",
        "--checkpoint",
        str(checkpoint),
        "--data",
        str(small_navsim),
        "--device",
        "cpu",
    ]
    result = runner.invoke(app, [*base, "--out", str(out), "--tokens", str(tokens), "--rounds", "0"])
    assert result.exit_code == 0, result.output
    with open(out, "rb") as f:
        assert sorted(pickle.load(f)["predictions"][0]) == sorted(picked)
    tokens.write_text("no-such-token\n", encoding="utf-8")
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "x.pkl"), "--tokens", str(tokens)])
    assert result.exit_code == 1 and "not in the dataset" in result.output
    assert not (tmp_path / "x.pkl").exists()


@pytest.mark.skipif(importlib.util.find_spec("navsim") is not None, reason="navsim is installed")
def test_submission_without_navsim_fails_in_one_line(checkpoint, small_navsim, tmp_path):
    _forget_navsim()
    args = ["navsim-submission", "--checkpoint", str(checkpoint), "--data", str(small_navsim)]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "s.pkl")])
    assert result.exit_code == 1 and "navsim" in result.output and "Traceback" not in result.output


def test_shipped_hydra_agent_config_matches_the_agent(navsim):
    import dawn_model.navsim_config as package

    path = Path(package.__file__).parent / "agent" / "dawn_agent.yaml"
    config = yaml.safe_load(path.read_text(encoding="utf-8"))
    module, _, name = config["_target_"].rpartition(".")
    assert module == "dawn_model.navsim_agent" and name == "DawnNavsimAgent"
    params = inspect.signature(navsim_agent.DawnNavsimAgent.__init__).parameters
    assert set(config) - {"_target_", "_convert_"} <= set(params)
    assert config["checkpoint_path"] == "???"  # hydra's mandatory value
