"""Resume: a training process killed with SIGKILL and resumed continues on exactly the loss curve of an
uninterrupted run; resuming refuses a changed configuration; the command line fails with one line."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from dawn_data.errors import DawnDataError
from dawn_model.train import checkpoint as ckpt
from tests.fixtures.training import (
    ROOT,
    TINY,
    losses,
    run_module,
    subprocess_env,
    tiny_pipeline_text,
    train_stage,
)


def test_stage1_killed_and_resumed_matches_the_uninterrupted_run(tmp_path, synth_dataset, stage1_run):
    run = tmp_path / "killed"
    args = [
        "-m",
        "dawn_model.train",
        "train",
        "--stage",
        "1",
        "--pipeline",
        str(TINY),
        "--data",
        str(synth_dataset),
        "--out",
        str(run),
        "--split",
        "all",
        "--workers",
        "1",
        "--checkpoint-every",
        "4",
    ]
    proc = subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        env=subprocess_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 240
    try:
        while not ckpt.list_checkpoints(run):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint appeared"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "final").exists(), "the run finished before it could be killed"
    killed_at = int(ckpt.read_state(ckpt.latest_checkpoint(run))["step"])
    assert 4 <= killed_at < 80
    run_module("dawn_model.train", *args[2:], "--resume")
    resumed = losses(run)
    assert len(resumed) == 80 and (run / "final" / ckpt.MODEL_FILE).exists()
    # the uninterrupted fixture run (same seed, same pipeline) drew the same masks and batches
    assert resumed == losses(stage1_run)
    assert (
        ckpt.read_tensors(run / "final", ckpt.MODEL_FILE).keys()
        == ckpt.read_tensors(stage1_run / "final", ckpt.MODEL_FILE).keys()
    )
    a, b = (
        ckpt.read_tensors(run / "final", ckpt.TEACHER_FILE),
        ckpt.read_tensors(stage1_run / "final", ckpt.TEACHER_FILE),
    )
    assert all((a[k] - b[k]).abs().max() < 1e-6 for k in a)


def test_stage4_resumed_mid_epoch_matches_and_refuses_changed_runs(
    tmp_path, resampler_cache, stage3_run, stage4_run
):
    run = tmp_path / "s4"
    train_stage(4, run, cache=resampler_cache, init=stage3_run, max_steps=10)
    assert len(losses(run)) == 10 and not (run / "final").exists()
    with pytest.raises(DawnDataError, match="pass --resume"):
        train_stage(4, run, cache=resampler_cache, init=stage3_run)
    changed = tmp_path / "changed.toml"
    changed.write_text(tiny_pipeline_text(stage4={"lr": 1e-3}))
    with pytest.raises(DawnDataError, match="pipeline differs from the interrupted run"):
        train_stage(4, run, cache=resampler_cache, init=stage3_run, resume=True, pipeline=changed)
    # another parent: stage 3's earliest kept checkpoint, whose weights are not its final ones
    earlier = ckpt.list_checkpoints(stage3_run)[0]
    final = stage3_run / "final"
    assert (earlier / ckpt.MODEL_FILE).read_bytes() != (final / ckpt.MODEL_FILE).read_bytes()
    with pytest.raises(DawnDataError, match=r"inputs differ from the interrupted run's \(parent\.s"):
        train_stage(4, run, cache=resampler_cache, init=earlier, resume=True)
    # the same parent read from another folder is the same input
    moved = tmp_path / "moved-stage3"
    shutil.copytree(final, moved)
    train_stage(4, run, cache=resampler_cache, init=moved, resume=True, max_steps=11)
    assert len(losses(run)) == 11
    train_stage(4, run, cache=resampler_cache, init=stage3_run, resume=True)
    # diffusion noise and timesteps come from (seed, step), so the resumed steps repeat the uninterrupted ones
    assert losses(run) == losses(stage4_run)
    assert losses(run, "l2") == losses(stage4_run, "l2")
    # a finished run resumes to a no-op
    train_stage(4, run, cache=resampler_cache, init=stage3_run, resume=True)
    assert len(losses(run)) == len(losses(stage4_run))


def test_train_command_fails_with_one_line_and_plots(tmp_path, synth_dataset, resampler_cache, stage1_run):
    from dawn_model.train.__main__ import app

    runner = CliRunner()
    result = runner.invoke(
        app, ["train", "--stage", "1", "--pipeline", str(TINY), "--out", str(tmp_path / "r")]
    )
    assert result.exit_code == 1
    assert "stage 1 pretrains on video: pass --data DATASET" in result.output
    result = runner.invoke(app, ["train", "--stage", "3", "--pipeline", str(tmp_path / "missing.toml")])
    assert result.exit_code == 1 and "pipeline file does not exist" in result.output
    result = runner.invoke(
        app, ["train", "--stage", "1", "--pipeline", str(TINY), "--data", str(synth_dataset), "--stride", "3"]
    )
    assert (
        result.exit_code == 1
        and "no window index with history 4 and future 4 (have: h4-f4-s1)" in result.output
    )
    result = runner.invoke(
        app,
        ["train", "--stage", "3", "--pipeline", str(TINY), "--cache", str(resampler_cache), "--stride", "2"],
    )
    assert result.exit_code == 1 and "--stride applies to --data only" in result.output
    result = runner.invoke(app, ["train", "--stage", "5", "--pipeline", str(TINY)])
    assert result.exit_code == 2  # usage error
    png = tmp_path / "curves.png"
    result = runner.invoke(app, ["plot-run", str(stage1_run), "--out", str(png)])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    result = runner.invoke(app, ["plot-run", str(tmp_path)])
    assert result.exit_code == 1 and "no metrics recorded" in result.output


def test_resume_compares_the_inputs_not_the_folders_they_were_read_from(tmp_path):
    import json

    from dawn_model.train.loop import RUN_FILE, _check_run

    def lineage(folder: str, fingerprint: str) -> dict:
        data = {"path": folder, "fingerprint": fingerprint, "windows": 40}
        return {"data": data, "parent": None, "blocks": (2, 4)}  # a tuple the run file holds as a list

    run = tmp_path / "run"
    run.mkdir()
    head = {"stage": 1, "pipeline": {"name": "tiny"}, "world_size": 1, "total_steps": 8, "global_batch": 4}
    before = lineage("/data/a", "f0")
    (run / RUN_FILE).write_text(json.dumps({**head, **before}), encoding="utf-8")
    moved = lineage("/elsewhere/a", "f0")
    assert _check_run(run, {**head, **moved}, True, moved)["data"]["fingerprint"] == "f0"
    other = lineage("/data/a", "f1")
    with pytest.raises(DawnDataError, match=r"data\.fingerprint: 'f0' then, 'f1' now"):
        _check_run(run, {**head, **other}, True, other)
    fewer = {**before, "data": {**before["data"], "windows": 39}}
    with pytest.raises(DawnDataError, match=r"data\.windows: 40 then, 39 now"):
        _check_run(run, {**head, **fewer}, True, fewer)
