"""The four stages on the synthetic corpus: each loss falls, each stage trains only its modules and hands
the right weights on, and stage 4 only starts from a matching stage-3 run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dawn_data.errors import DawnDataError
from dawn_model.config import load_pipeline
from dawn_model.train import checkpoint as ckpt
from tests.fixtures.training import TINY, first_last_ratio, losses, train_stage


def _weights(run):
    return ckpt.read_tensors(ckpt.resolve_checkpoint(run), ckpt.MODEL_FILE)


def _changed(a: dict, b: dict, prefix: str) -> bool:
    keys = [k for k in a if k.startswith(prefix)]
    assert keys, prefix
    return any(not torch.equal(a[k], b[k]) for k in keys)


def test_stage1_jepa_loss_falls_and_the_teacher_follows(stage1_run):
    assert len(losses(stage1_run)) == 80  # 10 epochs x 66 windows // 8
    assert first_last_ratio(stage1_run) < 0.9
    final = ckpt.resolve_checkpoint(stage1_run)
    assert final.name == "final" and not (final / ckpt.OPTIMIZER_FILE).exists()
    student, teacher = _weights(stage1_run), ckpt.read_tensors(final, ckpt.TEACHER_FILE)
    extra = ckpt.read_tensors(final, ckpt.EXTRA_FILE)
    assert (
        any(k.startswith("jepa_predictor.blocks.") for k in extra) and "jepa_predictor.mask_tokens" in extra
    )
    keys = [k for k in teacher if k.startswith("encoder.")]
    assert len(keys) == len([k for k in student if k.startswith("encoder.")])
    # EMA with momentum >= 0.99: the teacher has left the initial weights towards the student, but lags it
    init = _fresh_weights()
    k = "encoder.blocks.0.attn.qkv.weight"
    moved, student_moved = (teacher[k] - init[k]).norm(), (student[k] - init[k]).norm()
    assert 0 < moved < 0.5 * student_moved
    assert (teacher[k] - student[k]).norm() < student_moved
    state = ckpt.read_state(final)
    assert state["stage"] == 1 and state["step"] == 80 and len(state["rng"]) == 1


def _fresh_weights():
    from dawn_model.train.lineage import build_model

    return build_model(load_pipeline(TINY), seed=0).state_dict()


def test_stage2_resampler_loss_falls_with_teacher_resampler(stage1_run, stage2_run):
    assert first_last_ratio(stage2_run) < 0.6
    assert first_last_ratio(stage2_run, "reconstruction") < 0.8
    s1, s2 = _weights(stage1_run), _weights(stage2_run)
    assert not _changed(s1, s2, "encoder.")  # the encoder is frozen in stage 2
    assert _changed(s1, s2, "resampler.")
    assert not _changed(s1, s2, "predictor.") and not _changed(s1, s2, "denoiser.")
    # the decoder and the auxiliary planner are stage-2 modules: in the checkpoint's extra state only
    assert not any(k.startswith(("aux_", "decoder.")) for k in s2)
    extra = ckpt.read_tensors(ckpt.resolve_checkpoint(stage2_run), ckpt.EXTRA_FILE)
    assert {k.split(".")[0] for k in extra} == {"decoder", "aux_denoiser", "aux_head"}
    t1 = ckpt.read_tensors(ckpt.resolve_checkpoint(stage1_run), ckpt.TEACHER_FILE)
    t2 = ckpt.read_tensors(ckpt.resolve_checkpoint(stage2_run), ckpt.TEACHER_FILE)
    assert all(torch.equal(t1[k], t2[k]) for k in t1)  # the stage-1 teacher encoder is carried unchanged
    assert any(k.startswith("resampler.") for k in t2)
    # the normaliser was fitted to the corpus' future poses (x grows with the horizon)
    mean = s2["normalizer.mean"]
    assert mean[0, 0] > 0.5 and torch.all(mean[1:, 0] > mean[:-1, 0])
    assert ckpt.read_state(ckpt.resolve_checkpoint(stage2_run))["lineage"]["latents"]["level"] == "encoder"


def test_stage3_world_loss_falls_and_only_the_predictor_trains(stage2_run, stage3_run):
    assert first_last_ratio(stage3_run) < 0.3
    s2, s3 = _weights(stage2_run), _weights(stage3_run)
    for frozen in ("encoder.", "resampler.", "denoiser.", "action_head."):
        assert not _changed(s2, s3, frozen), frozen
    assert _changed(s2, s3, "predictor.") and _changed(s2, s3, "conditioning.")


def test_stage3_online_latents_match_the_cache(tmp_path, synth_dataset, stage2_run, stage3_run):
    # the same stage recomputing z and z_target from video at every step: same losses up to bf16 storage
    online = train_stage(3, tmp_path / "online", data=synth_dataset, init=stage2_run, max_steps=3)
    np.testing.assert_allclose(losses(online), losses(stage3_run)[:3], rtol=2e-2)


def test_stage4_joint_loss_falls_and_plans(resampler_cache, stage3_run, stage4_run):
    from dawn_data.latent_cache import LatentCache
    from dawn_model.serialization import load_model

    assert first_last_ratio(stage4_run) < 0.75
    # with mode anchors the scores have a target to learn: the nearest anchor's mode
    assert first_last_ratio(stage4_run, "classification") < 0.8
    assert first_last_ratio(stage4_run, "l2") < 0.5  # metres, winner mode of the last round
    assert first_last_ratio(stage4_run, "world") < 0.5
    s3, s4 = _weights(stage3_run), _weights(stage4_run)
    assert not _changed(s3, s4, "encoder.") and not _changed(s3, s4, "resampler.")
    assert (
        _changed(s3, s4, "denoiser.") and _changed(s3, s4, "action_head.") and _changed(s3, s4, "predictor.")
    )
    model = load_model(ckpt.resolve_checkpoint(stage4_run) / ckpt.MODEL_FILE).eval()
    cache = LatentCache(resampler_cache)
    z = torch.from_numpy(cache.read("z", [0, 1]))
    out = model.plan_from_latents(
        z,
        torch.zeros(2, 5 + 3 * 2),
        torch.ones(2, dtype=torch.long),
        generator=torch.Generator().manual_seed(0),
    )
    assert out.trajectory.shape == (2, 4, 3) and torch.isfinite(out.trajectory).all()
    # a trained planner drives forward: x grows along the horizon
    assert torch.all(out.trajectory[:, -1, 0] > out.trajectory[:, 0, 0])


def test_stage4_predictor_starts_from_stage3(resampler_cache, stage3_run):
    from dawn_model.train.stage4 import Stage4Task

    task = Stage4Task(load_pipeline(TINY), cache=resampler_cache, init=stage3_run, split="all")
    s3 = _weights(stage3_run)
    own = task.model.state_dict()
    assert all(torch.equal(own[k], s3[k]) for k in s3 if k.startswith("predictor."))
    trained = {n for n, p in task.model.named_parameters() if p.requires_grad}
    assert trained and all(
        n.split(".")[0] in {"predictor", "denoiser", "action_head", "conditioning"} for n in trained
    )


def test_stage4_refuses_parents_that_do_not_match(tmp_path, resampler_cache, stage2_run, stage3_run):
    from dawn_model.train.stage4 import Stage4Task

    pipeline = load_pipeline(TINY)
    with pytest.raises(DawnDataError, match="pass --init"):
        Stage4Task(pipeline, cache=resampler_cache, split="all")
    with pytest.raises(DawnDataError, match="is a stage-2 checkpoint"):
        Stage4Task(pipeline, cache=resampler_cache, init=stage2_run, split="all")
    other = tmp_path / "stage3"
    shutil.copytree(ckpt.resolve_checkpoint(stage3_run), other)
    state = json.loads((other / ckpt.STATE_FILE).read_text())
    state["lineage"]["latents"]["checkpoint_sha256"] = "1" * 64
    (other / ckpt.STATE_FILE).write_text(json.dumps(state))
    with pytest.raises(DawnDataError, match="trained its predictor on latents of checkpoint 111111111111"):
        Stage4Task(pipeline, cache=resampler_cache, init=other, split="all")
