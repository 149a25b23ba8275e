"""`dawn-data export lerobot`: the export read back by a stand-in of LeRobot's reader, frame by frame
against the unified dataset (poses, dynamics, video pixels, tasks, timestamps, episode layout)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dawn_data.cli import app
from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.export.lerobot import ExportOptions, export_lerobot, next_step_actions
from dawn_data.targets import poses_in_frame
from tests.fixtures.lerobot_standin import StandInLeRobotDataset

runner = CliRunner()
VIDEO_KEY = "observation.images.CAM_FRONT"


def run(*args) -> tuple[int, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


@pytest.fixture(scope="module")
def pattern_dataset(tmp_path_factory) -> Path:
    """The pattern source (tests/fixtures/pattern_source.py) as a unified dataset: 3 usable logs, one val."""
    from dawn_data import sources

    sources.SOURCES["pattern"] = "tests.fixtures.pattern_source:PatternSource"
    root = tmp_path_factory.mktemp("pattern")
    (root / "src").mkdir()
    convert("pattern", root / "src", root / "ds", options=ConvertOptions(width=160, height=96))
    return root / "ds"


@pytest.fixture(scope="module")
def covla_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("covla")
    assert run("synth", "covla", "--out", root / "raw", "--logs", 1, "--seconds", 5)[0] == 0
    code, text = run("convert", "covla", "--src", root / "raw", "--out", root / "ds", "--size", "256x128")
    assert code == 0, text
    return root / "ds"


@pytest.fixture(scope="module")
def exported(pattern_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lerobot"
    code, text = run("export", "lerobot", pattern_dataset, "--out", out)
    assert code == 0, text
    assert "3 episodes" in text
    return out


def test_layout_and_info(exported, pattern_dataset):
    ds = Dataset(pattern_dataset)
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 2 and isinstance(info["fps"], int)
    assert info["total_episodes"] == ds.logs.height == 3
    assert info["total_frames"] == ds.info["num_frames"]
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    features = info["features"]
    assert features[VIDEO_KEY]["shape"] == [96, 160, 3]
    assert features[VIDEO_KEY]["names"] == ["height", "width", "channels"]
    video_info = features[VIDEO_KEY]["info"]
    assert (video_info["video.codec"], video_info["video.fps"], video_info["video.pix_fmt"]) == (
        "h264",
        2,
        "yuv420p",
    )
    assert {k: (f["dtype"], f["shape"]) for k, f in features.items() if k != VIDEO_KEY} == {
        "observation.state": ("float32", [5]),
        "observation.ego_pose": ("float32", [4]),
        "observation.driving_command": ("int8", [1]),
        "observation.timestamp_us": ("int64", [1]),
        "action": ("float32", [3]),
        "timestamp": ("float32", [1]),
        "frame_index": ("int64", [1]),
        "episode_index": ("int64", [1]),
        "index": ("int64", [1]),
        "task_index": ("int64", [1]),
    }
    # Train logs first, then val: each split is one episode range.
    assert info["splits"] == {"train": "0:2", "val": "2:3"}
    for path in (
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
        "meta/stats.json",
        f"videos/{VIDEO_KEY}/chunk-000/file-000.mp4",
        "README.md",
    ):
        assert (exported / path).is_file(), path
    card = (exported / "README.md").read_text()
    assert '- "LeRobot"' in card and 'data_files: "data/*/*.parquet"' in card


def test_episodes_index_frames_exactly(exported, pattern_dataset):
    ds = Dataset(pattern_dataset)
    reader = StandInLeRobotDataset(exported)
    logs = {r["log_id"]: r for r in ds.logs.to_dicts()}
    assert [e["log_id"] for e in reader.episodes] == ["log-a", "log-short", "log-b"]
    start = 0
    for e, ep in enumerate(reader.episodes):
        n = logs[ep["log_id"]]["num_frames"]
        assert ep["episode_index"] == e and ep["length"] == n and ep["split"] == logs[ep["log_id"]]["split"]
        assert ep["resample_gaps"] == logs[ep["log_id"]]["resample_gaps"]
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (start, start + n)
        # Segment boundaries are whole frames: exact, not accumulated durations.
        assert ep[f"videos/{VIDEO_KEY}/from_timestamp"] == start / 2
        assert ep[f"videos/{VIDEO_KEY}/to_timestamp"] == (start + n) / 2
        start += n
    assert start == len(reader)


def test_every_frame_matches_the_unified_dataset(exported, pattern_dataset):
    ds = Dataset(pattern_dataset)
    reader = StandInLeRobotDataset(exported)
    index = 0
    for ep in reader.episodes:
        lid = ep["log_id"]
        frames = ds.frames(log_id=lid).sort("frame_index")
        video = ds.read_video(lid, list(range(frames.height)))
        pose = frames.select("ego_x", "ego_y", "ego_z", "ego_yaw").to_numpy()
        origin = np.array([ep["ego_origin_x"], ep["ego_origin_y"], ep["ego_origin_z"]])
        np.testing.assert_array_equal(origin, pose[0, :3])
        for k in range(frames.height):
            item = reader[index]
            assert (item["index"], item["episode_index"], item["frame_index"]) == (
                index,
                ep["episode_index"],
                k,
            )
            assert item["timestamp"] == np.float32(k / 2)
            assert item["observation.timestamp_us"] == frames["timestamp_us"][k]
            got = item["observation.ego_pose"].astype(np.float64)
            np.testing.assert_allclose(got[:3] + origin, pose[k, :3], atol=1e-4)
            assert abs(got[3] - pose[k, 3]) < 1e-6
            state = frames.select("ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_yaw_rate").row(k)
            np.testing.assert_allclose(item["observation.state"], np.array(state, dtype=float), atol=1e-6)
            assert item["observation.driving_command"] == frames["driving_command"][k]
            if k + 1 < frames.height:
                step = poses_in_frame(*pose[k + 1, [0, 1, 3]], *pose[k, [0, 1, 3]])
                np.testing.assert_allclose(item["action"], step, atol=1e-5)
            else:
                assert np.isnan(item["action"]).all()  # no next frame: no label
            assert item["task"] == "go straight"  # the pattern source drives straight (command 1)
            # The joined video holds the very same pixels at the episode's offset.
            np.testing.assert_array_equal(
                (item[VIDEO_KEY] * 255).round().astype(np.uint8), video[k].transpose(2, 0, 1)
            )
            index += 1


def test_stats_describe_the_stored_values(exported):
    reader = StandInLeRobotDataset(exported)
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    assert set(stats) == set(reader.features)
    state = np.stack(reader.data.column("observation.state").to_pylist()).astype(np.float32)
    s = stats["observation.state"]
    assert s["count"] == [len(reader)]
    np.testing.assert_allclose(s["mean"], np.nanmean(state, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s["q50"], np.nanquantile(state, 0.5, axis=0), rtol=1e-6)
    assert s["min"] == np.nanmin(state, axis=0).tolist()
    video = stats[VIDEO_KEY]
    assert np.asarray(video["mean"]).shape == (3, 1, 1) and video["count"] == [len(reader)]
    assert all(0 <= v <= 1 for v in np.ravel(video["min"] + video["max"]))
    # Each episode row carries its own stats, as LeRobot writes them.
    episodes = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    counts = [c[0] for c in episodes.column("stats/observation.state/count").to_pylist()]
    assert counts == episodes.column("length").to_pylist()


def test_captions_become_tasks(covla_dataset, tmp_path):
    out = tmp_path / "lr"
    export_lerobot(covla_dataset, out)
    reader = StandInLeRobotDataset(out)
    captions = Dataset(covla_dataset).frames()["caption"].to_list()
    assert all(captions)
    assert [reader[i]["task"] for i in range(len(reader))] == [c.strip() for c in captions]
    assert set(reader.episodes[0]["tasks"]) == set(reader.tasks) == {c.strip() for c in captions}
    by_command = tmp_path / "lr-command"
    export_lerobot(covla_dataset, by_command, ExportOptions(tasks="command"))
    assert set(StandInLeRobotDataset(by_command).tasks) <= {
        "turn left",
        "go straight",
        "turn right",
        "follow the lane",
    }


def test_small_file_limits_spread_episodes_over_files_and_chunks(exported, pattern_dataset, tmp_path):
    out = tmp_path / "split-files"
    # Limits far below one episode's size: one episode per file, two files per chunk folder.
    summary = export_lerobot(
        pattern_dataset, out, ExportOptions(chunks_size=2, data_file_mb=1e-6, video_file_mb=1e-6)
    )
    assert (summary.data_files, summary.video_files) == (3, 3)
    assert (out / "data" / "chunk-001" / "file-000.parquet").exists()
    assert (out / "videos" / VIDEO_KEY / "chunk-001" / "file-000.mp4").exists()
    single, spread = StandInLeRobotDataset(exported), StandInLeRobotDataset(out)
    assert [ep[f"videos/{VIDEO_KEY}/from_timestamp"] for ep in spread.episodes] == [0.0, 0.0, 0.0]
    assert [(ep["data/chunk_index"], ep["data/file_index"]) for ep in spread.episodes] == [
        (0, 0),
        (0, 1),
        (1, 0),
    ]
    for i in range(0, len(single), 3):
        a, b = single[i], spread[i]
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])


def test_next_step_actions_use_only_the_next_frame():
    pose = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, np.pi / 2], [1.0, 2.0, 0.0, np.pi / 2]])
    actions = next_step_actions(pose)
    np.testing.assert_allclose(actions[0], [1.0, 0.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(actions[1], [2.0, 0.0, 0.0], atol=1e-12)  # 2 m ahead after the left turn
    assert np.isnan(actions[2]).all()
    # Cutting the log after frame 1 changes nothing before it but the new last label.
    np.testing.assert_array_equal(next_step_actions(pose[:2])[0], actions[0])


def test_bad_input_is_one_line_and_leaves_nothing(pattern_dataset, exported, tmp_path):
    code, text = run("export", "lerobot", pattern_dataset, "--out", exported)
    assert code == 1 and "exists" in text and len(text.strip().splitlines()) == 1

    # A dataset whose logs use different cameras cannot be one set of LeRobot features.
    mixed = tmp_path / "mixed"
    _copy_dataset(pattern_dataset, mixed)
    logs = pl.read_parquet(mixed / "meta" / "logs.parquet")
    logs.with_columns(
        pl.when(pl.col("log_id") == "log-b")
        .then(pl.lit("CAM_BACK"))
        .otherwise(pl.col("camera"))
        .alias("camera")
    ).write_parquet(mixed / "meta" / "logs.parquet")
    code, text = run("export", "lerobot", mixed, "--out", tmp_path / "out")
    assert code == 1 and "same cameras" in text and "info.json" in text
    assert not (tmp_path / "out").exists()

    # A missing video fails the export without leaving a folder or temporary files behind.
    broken = tmp_path / "broken"
    _copy_dataset(pattern_dataset, broken)
    (broken / "videos" / "CAM_FRONT" / "log-b.mp4").unlink()
    code, text = run("export", "lerobot", broken, "--out", tmp_path / "out")
    assert code == 1 and "log-b.mp4" in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "mixed"]

    code, text = run("export", "lerobot", pattern_dataset, "--out", tmp_path / "x", "--tasks", "nope")
    assert code == 2


def test_whole_frame_rate_required(tmp_path, pattern_source):
    convert("pattern", pattern_source, tmp_path / "ds", options=ConvertOptions(fps=2.5, width=160, height=96))
    code, text = run("export", "lerobot", tmp_path / "ds", "--out", tmp_path / "out")
    assert code == 1 and "whole frame rate" in text and "info.json" in text


def _copy_dataset(src: Path, dst: Path) -> None:
    import shutil

    shutil.copytree(src, dst)
