"""Causality of the model's inputs: what happens after a window's anchor changes none of them.

A converted dataset is copied twice: once as it is, once with every frame after the anchor
perturbed (ego poses and dynamics, agents, driving command, and the video frames themselves).
The inputs the training and evaluation code build for that window - ego status with history
poses and command (`dawn_data.targets.window_targets`), the evaluation scene's ego status and the
baselines' features (`eval.scenes`, `eval.baselines`), and the clip (`dawn_data.reader_pool.read_frames`,
the reader training and evaluation use) - must be identical in both; the planning target must not.
Both copies re-encode their videos with the converter's writer, so a video encoder that let later
frames shape earlier ones (look-ahead rate control) would show up here too.

The NAVSIM agent adapter builds the ego status from NAVSIM's `AgentInput`: fed the dataset's own
history frames, it must produce the vector training produced for that window.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.ego_status import EGO_STATUS_COLUMNS
from dawn_data.geometry import poses_in_frame
from dawn_data.reader_pool import ReaderPool, read_frames
from dawn_data.schema import arrow_schema
from dawn_data.synth import get_writer
from dawn_data.targets import window_targets
from dawn_data.video import VideoReader, VideoWriter
from dawn_data.windows import build_index
from dawn_model import navsim_agent
from dawn_model.eval.baselines import ego_status_features
from dawn_model.eval.scenes import load_scenes, stack_scenes

HISTORY, FUTURE, HISTORY_POSES = 4, 8, 3
SIZE = (128, 64)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("causal-model")
    get_writer("navsim")(base / "src", logs=1, seconds=10.0, seed=0)
    convert("navsim", base / "src", base / "ds", options=ConvertOptions(width=SIZE[0], height=SIZE[1]))
    build_index(Dataset(base / "ds"), history=HISTORY, future=FUTURE, stride=1)
    return base / "ds"


def _copy(ds: Path, dst: Path, anchor: int | None, rng: np.random.Generator) -> Path:
    """The dataset re-encoded; with `anchor`, every frame after it perturbed."""
    shutil.copytree(ds, dst)
    d = Dataset(dst)
    (log_id,) = d.log_ids
    files = sorted((dst / "data").glob("frames-*.parquet"))
    for path in files:
        frames = pl.from_arrow(pq.read_table(path))
        if anchor is not None:
            after = pl.col("frame_index") > anchor
            n = frames.filter(after).height
            noise = pl.Series(rng.normal(0.0, 3.0, frames.height))
            frames = frames.with_columns(
                *[pl.when(after).then(pl.col(c) + noise).otherwise(pl.col(c)).alias(c) for c in
                  ("ego_x", "ego_y", "ego_yaw", "ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_yaw_rate")],
                pl.when(after).then(pl.lit(0, dtype=pl.Int8)).otherwise(pl.col("driving_command"))
                .alias("driving_command"),
            )  # fmt: skip
            agents = frames["agents"].to_list()
            for k in range(frames.height - n, frames.height):
                agents[k] = [{**a, "x": a["x"] + 7.0, "vx": 9.0} for a in agents[k] or []]
            frames = frames.with_columns(pl.Series("agents", agents, dtype=frames.schema["agents"]))
        pq.write_table(frames.to_arrow().cast(arrow_schema("frames")), path)
    video = d.video_path(log_id)
    with VideoReader(video) as reader:
        pixels = np.stack(list(reader.iter_frames()))
    if anchor is not None:
        pixels[anchor + 1 :] = rng.integers(0, 255, pixels[anchor + 1 :].shape, dtype=np.uint8)
    with VideoWriter(video, d.fps, SIZE[0], SIZE[1]) as writer:
        for frame in pixels:
            writer.write(frame)
    return dst


def _inputs(root: Path, anchor: int) -> dict[str, np.ndarray]:
    ds = Dataset(root)
    windows = ds.windows(HISTORY, FUTURE, 1)
    row = windows.filter(pl.col("anchor_frame") == anchor)
    t = window_targets(ds, row, list(EGO_STATUS_COLUMNS), FUTURE, HISTORY_POSES)
    (scene,) = load_scenes(ds, window_ids=row["window_id"].to_list(), history=HISTORY, future=FUTURE)
    pool = ReaderPool()
    try:
        clip = read_frames(pool, ds.video_path(row["log_id"][0]), anchor - HISTORY + 1, anchor)
    finally:
        pool.close()
    return {
        "ego_status": t.ego_status[0],
        "command": t.command,
        "scene_status": np.r_[scene.velocity, scene.acceleration, scene.yaw_rate, scene.command],
        "scene_history": scene.history,
        "baseline_features": ego_status_features(stack_scenes([scene])),
        "clip": clip,
        "target": t.trajectory[0],
    }


@pytest.mark.parametrize("anchor", [3, 6, 11])
def test_perturbing_every_frame_after_the_anchor_changes_no_model_input(dataset, tmp_path, anchor):
    rng = np.random.default_rng(anchor)
    same = _inputs(_copy(dataset, tmp_path / "same", None, rng), anchor)
    perturbed = _inputs(_copy(dataset, tmp_path / "perturbed", anchor, rng), anchor)
    for name in same:
        if name == "target":
            assert not np.allclose(same[name], perturbed[name])  # the perturbation is real
        else:
            np.testing.assert_array_equal(same[name], perturbed[name], err_msg=name)
    assert np.isfinite(same["ego_status"]).all()  # anchors have a past: every status value is known


def test_navsim_agent_builds_the_ego_status_training_builds(dataset):
    ds = Dataset(dataset)
    frames = ds.frames().sort("frame_index")
    poses = frames.select("ego_x", "ego_y", "ego_yaw").to_numpy()
    windows = ds.windows(HISTORY, FUTURE, 1)
    targets = window_targets(ds, windows, list(EGO_STATUS_COLUMNS), FUTURE, HISTORY_POSES)
    for i, anchor in enumerate(windows["anchor_frame"].to_list()):
        history = range(anchor - HISTORY + 1, anchor + 1)
        local = poses_in_frame(*poses[list(history)].T, *poses[anchor])  # NAVSIM's local ego poses
        statuses = []
        for j, pose in zip(history, local):
            r = frames.row(j, named=True)
            one_hot = np.eye(4)[r["driving_command"]]
            statuses.append(
                SimpleNamespace(
                    ego_pose=pose,
                    ego_velocity=np.array([r["ego_vx"], r["ego_vy"]]),
                    ego_acceleration=np.array([r["ego_ax"], r["ego_ay"]]),
                    driving_command=one_hot,
                )
            )
        status = navsim_agent.ego_status_input(SimpleNamespace(ego_statuses=statuses))
        vector = status.vector(list(EGO_STATUS_COLUMNS), HISTORY_POSES)
        np.testing.assert_allclose(vector, targets.ego_status[i], rtol=1e-6, atol=1e-6)
        assert status.command == targets.command[i]


def test_info_json_marks_each_columns_provenance_and_the_command_convention(dataset):
    from dawn_data.schema import command_convention, provenance
    from dawn_data.validate import validate

    info = Dataset(dataset).info
    assert info["provenance"] == {"navsim": provenance("navsim")}
    assert info["provenance"]["navsim"]["driving_command"] == ["measured"]
    assert info["driving_command_convention"] == {"navsim": command_convention("navsim")}
    assert validate(dataset) == []
