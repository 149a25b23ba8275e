"""DDP: the same command under torchrun with 2 CPU ranks (gloo) ends with the weights of a single process
that trains on the same global batch."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from dawn_model.train import checkpoint as ckpt
from tests.fixtures.training import ROOT, losses, subprocess_env, tiny_pipeline_text, train_stage


def test_two_ranks_equal_one_process_on_the_global_batch(tmp_path, resampler_cache, stage2_run):
    per_rank, single = tmp_path / "per_rank.toml", tmp_path / "single.toml"
    per_rank.write_text(tiny_pipeline_text(stage3={"batch_size": 4}))
    single.write_text(tiny_pipeline_text(stage3={"batch_size": 8}))
    ddp_run, one_run = tmp_path / "ddp", tmp_path / "one"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "dawn_model.train",
            "train",
            "--stage",
            "3",
            "--pipeline",
            str(per_rank),
            "--cache",
            str(resampler_cache),
            "--out",
            str(ddp_run),
            "--split",
            "all",
            "--workers",
            "0",
            "--max-steps",
            "5",
            "--device",
            "cpu",
        ],
        cwd=ROOT,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((ddp_run / "run.json").read_text())
    assert info["world_size"] == 2 and info["global_batch"] == 8
    train_stage(3, one_run, cache=resampler_cache, pipeline=single, max_steps=5)
    a = ckpt.read_tensors(ckpt.latest_checkpoint(ddp_run), ckpt.MODEL_FILE)
    b = ckpt.read_tensors(ckpt.latest_checkpoint(one_run), ckpt.MODEL_FILE)
    start = ckpt.read_tensors(ckpt.resolve_checkpoint(stage2_run), ckpt.MODEL_FILE)
    assert a.keys() == b.keys()
    trained = [k for k in a if k.startswith("predictor.")]
    moved = max(float((b[k] - start[k]).abs().max()) for k in trained)
    assert moved > 1e-3  # five AdamW steps moved the weights ...
    diff = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert diff < 1e-5  # ... identically in both runs, up to the order of float sums
    np.testing.assert_allclose(losses(ddp_run), losses(one_run), rtol=1e-5)
