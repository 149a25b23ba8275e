"""Training infrastructure without data: schedules, sharding, masks, the mask-token predictor,
checkpoints, metrics files and plots."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
import torch
from torch import nn

from dawn_model.config import StageConfig
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.distributed import DistEnv, ShardedBatchSampler, epoch_permutation, steps_per_epoch
from dawn_model.train.jepa_predictor import JepaPredictor, JepaPredictorConfig, predictor_config_for
from dawn_model.train.logging import METRICS_FILE, MetricsLogger, read_metrics, truncate_metrics
from dawn_model.train.loop import step_generator
from dawn_model.train.masks import VJEPA2_MASKS, BlockMaskSpec, block_size, sample_masks, step_rng
from dawn_model.train.plot import loss_series, plot_run
from dawn_model.train.schedule import Schedule, param_groups


# schedules ---------------------------------------------------------------------------------------------
def test_schedule_warms_up_linearly_then_decays_by_cosine():
    cfg = StageConfig(
        epochs=10, lr=1e-4, lr_start=5e-5, lr_final=1e-6, warmup_epochs=2, ema_start=0.996, ema_end=0.999
    )
    s = Schedule.from_stage(cfg, steps_per_epoch=50)
    assert (s.total_steps, s.warmup_steps) == (500, 100)
    assert s.lr(0) == pytest.approx(5e-5)
    assert s.lr(50) == pytest.approx(7.5e-5)  # halfway through the warm-up
    assert s.lr(100) == pytest.approx(1e-4)  # peak at the end of the warm-up
    mid = 100 + (399 // 2)
    assert s.lr(mid) == pytest.approx(
        1e-6 + 0.5 * (1e-4 - 1e-6) * (1 + math.cos(math.pi * (mid - 100) / 399))
    )
    assert s.lr(499) == pytest.approx(1e-6)
    lrs = [s.lr(k) for k in range(500)]
    assert all(a <= b for a, b in zip(lrs[:100], lrs[1:101])) and all(
        a >= b for a, b in zip(lrs[100:], lrs[101:])
    )
    assert s.momentum(0) == pytest.approx(0.996) and s.momentum(499) == pytest.approx(0.999)
    assert s.momentum(250) == pytest.approx(0.996 + 0.003 * 250 / 499)
    assert s.weight_decay == 0.04


def test_weight_decay_only_on_weight_matrices():
    model = nn.Sequential(nn.Linear(4, 8), nn.LayerNorm(8), nn.Conv1d(8, 8, 3), nn.Embedding(5, 8))
    model.register_parameter("token", nn.Parameter(torch.zeros(1, 3, 8)))
    model[1].requires_grad_(False)
    decay, no_decay = param_groups(model, 0.04)
    assert {id(p) for p in decay["params"]} == {id(model[0].weight), id(model[2].weight)}
    assert {id(p) for p in no_decay["params"]} == {
        id(model[0].bias),
        id(model[2].bias),
        id(model[3].weight),
        id(model.token),
    }
    assert (decay["weight_decay"], no_decay["weight_decay"]) == (0.04, 0.0)


# sharding ----------------------------------------------------------------------------------------------
def test_ranks_of_a_step_hold_exactly_the_single_process_batch():
    n, b, world, seed = 103, 4, 3, 7
    per_epoch = steps_per_epoch(n, b, world)
    assert per_epoch == 8
    total = 3 * per_epoch
    single = ShardedBatchSampler(n, b * world, seed, DistEnv(), total)
    ranks = [ShardedBatchSampler(n, b, seed, DistEnv(rank=r, world_size=world), total) for r in range(world)]
    for step, whole in enumerate(single):
        parts = [s.indices(step) for s in ranks]
        assert sorted(sum(parts, [])) == sorted(whole)
        assert len(set(sum(parts, []))) == b * world  # no sample twice in one step
    # each epoch visits distinct samples, and epochs are shuffled differently
    epoch0 = sum((single.indices(k) for k in range(per_epoch)), [])
    assert len(set(epoch0)) == per_epoch * b * world
    assert single.indices(0) != single.indices(per_epoch)
    # resuming at step k yields the same batches as the uninterrupted sampler from k on
    resumed = list(ShardedBatchSampler(n, b * world, seed, DistEnv(), total, start_step=11))
    assert resumed == list(single)[11:]
    assert np.array_equal(epoch_permutation(n, seed, 2), epoch_permutation(n, seed, 2))


def test_sampler_refuses_a_dataset_smaller_than_the_global_batch():
    with pytest.raises(ValueError, match="cannot fill one global batch"):
        ShardedBatchSampler(7, 4, 0, DistEnv(rank=0, world_size=2), 10)


def test_step_generator_depends_on_seed_step_and_rank_only():
    a = torch.randn(5, generator=step_generator(1, 10, 0))
    assert torch.equal(a, torch.randn(5, generator=step_generator(1, 10, 0)))
    assert not torch.equal(a, torch.randn(5, generator=step_generator(1, 11, 0)))
    assert not torch.equal(a, torch.randn(5, generator=step_generator(1, 10, 1)))


# masks -------------------------------------------------------------------------------------------------
def test_multiblock_masks_partition_the_grid_and_follow_the_block_sizes():
    grid = (2, 16, 32)  # 256x512 clip of 4 frames
    rng = step_rng(0, 0, 1)
    assert block_size(VJEPA2_MASKS[0], grid, np.random.default_rng(0))[0] == 2  # full temporal extent
    for spec in VJEPA2_MASKS:
        m = sample_masks(spec, grid, batch=6, rng=rng)
        assert m.context.shape[0] == m.target.shape[0] == 6
        for ctx, tgt in zip(m.context, m.target):
            assert len(np.intersect1d(ctx, tgt)) == 0
            assert np.all(np.diff(ctx) > 0) and np.all(np.diff(tgt) > 0)
            assert ctx.min() >= 0 and max(ctx.max(), tgt.max()) < 2 * 16 * 32
        # a small box covers ~15 % of the plane and a large one ~70 % (less where the grid clips it);
        # the target is the union of the boxes, the context all the rest (cut to the batch's smallest)
        frac = m.target.shape[1] / (2 * 16 * 32)
        assert frac >= (0.15 if spec.num_blocks == 8 else 0.55)
        assert m.context.shape[1] + m.target.shape[1] <= 2 * 16 * 32
        assert m.context.shape[1] >= 1
    same = sample_masks(VJEPA2_MASKS[1], grid, 4, step_rng(3, 9, 1))
    again = sample_masks(VJEPA2_MASKS[1], grid, 4, step_rng(3, 9, 1))
    assert np.array_equal(same.context, again.context) and np.array_equal(same.target, again.target)


def test_masks_on_a_tiny_grid_keep_some_context():
    spec = BlockMaskSpec(spatial_scale=(0.9, 0.9), num_blocks=4)
    m = sample_masks(spec, (1, 2, 2), batch=8, rng=np.random.default_rng(1))
    assert m.context.shape[1] >= 1 and m.target.shape[1] >= 1
    rows = m.rows(1, 2)
    assert np.array_equal(rows.context, m.context[1::2])


def test_block_mask_spec_validates():
    with pytest.raises(ValueError):
        BlockMaskSpec(spatial_scale=(0.5, 0.2))
    with pytest.raises(ValueError):
        BlockMaskSpec(num_blocks=0)


# mask-token predictor ----------------------------------------------------------------------------------
def test_predictor_sizes_follow_the_encoder():
    from dawn_model.modules.encoder import EncoderConfig

    big = predictor_config_for(EncoderConfig())  # ViT-L
    assert (big.dim, big.depth, big.heads) == (384, 12, 12)
    small = predictor_config_for(EncoderConfig(dim=96, depth=3, heads=4))
    assert small.dim % small.heads == 0 and small.dim <= 48 and small.depth == 2


def test_predictor_predicts_at_targets_and_uses_their_positions():
    torch.manual_seed(0)
    pred = JepaPredictor(JepaPredictorConfig(dim=24, depth=2, heads=2), encoder_dim=16).eval()
    grid = (2, 2, 4)
    ctx_ids = torch.tensor([[0, 3, 9], [1, 2, 15]])
    tgt_ids = torch.tensor([[4, 5], [6, 7]])
    ctx = torch.randn(2, 3, 16)
    out = pred(ctx, ctx_ids, tgt_ids, grid, mask_index=0)
    assert out.shape == (2, 2, 16)
    # the same mask token at different positions gives different predictions (3D RoPE is applied)
    assert not torch.allclose(out[0, 0], out[0, 1], atol=1e-5)
    # swapping the order of targets swaps the outputs: each output belongs to its own target position
    swapped = pred(ctx, ctx_ids, tgt_ids.flip(1), grid, mask_index=0)
    torch.testing.assert_close(swapped, out.flip(1), atol=1e-5, rtol=1e-5)
    # the mask token of the other generator changes the prediction
    assert not torch.allclose(pred(ctx, ctx_ids, tgt_ids, grid, mask_index=1), out, atol=1e-5)


# checkpoints -------------------------------------------------------------------------------------------
class _Tiny(nn.Module):
    """Anything with a model configuration and a state dict is written like a DAWN."""

    def __init__(self) -> None:
        super().__init__()
        from dawn_model.config import ModelConfig

        self.cfg = ModelConfig()
        self.lin = nn.Linear(3, 2)


def test_checkpoint_round_trip_is_atomic_and_identifies_its_weights(tmp_path):
    model = _Tiny()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.lin(torch.randn(4, 3)).sum().backward()
    opt.step()
    run = tmp_path / "run"
    d = ckpt.write_checkpoint(
        ckpt.step_dir(run, 5),
        model,
        {"stage": 2, "step": 5, "rng": [ckpt.rng_state()]},
        teacher={"encoder.w": torch.ones(2)},
        extra={"p.w": torch.zeros(3)},
        optimizer=opt.state_dict(),
    )
    assert sorted(p.name for p in d.iterdir()) == sorted(
        [ckpt.MODEL_FILE, ckpt.TEACHER_FILE, ckpt.EXTRA_FILE, ckpt.OPTIMIZER_FILE, ckpt.STATE_FILE]
    )
    assert ckpt.read_state(d)["step"] == 5
    assert torch.equal(ckpt.read_tensors(d, ckpt.TEACHER_FILE)["encoder.w"], torch.ones(2))
    opt2 = torch.optim.AdamW(_Tiny().parameters(), lr=1e-3)
    opt2.load_state_dict(ckpt.read_optimizer(d))
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    sha = ckpt.checkpoint_sha256(d)
    assert len(sha) == 64
    # a half-written later checkpoint (killed before the rename) is invisible
    partial = run / "checkpoints" / ".step-00000009.tmp"
    partial.mkdir()
    (partial / ckpt.STATE_FILE).write_text("{")
    assert ckpt.latest_checkpoint(run) == d and ckpt.resolve_checkpoint(run) == d
    d7 = ckpt.write_checkpoint(ckpt.step_dir(run, 7), model, {"stage": 2, "step": 7})
    assert ckpt.latest_checkpoint(run) == d7
    ckpt.prune_checkpoints(run, keep=1)
    assert ckpt.list_checkpoints(run) == [d7]
    with torch.no_grad():
        model.lin.weight.add_(1.0)
    d7b = ckpt.write_checkpoint(ckpt.step_dir(run, 7), model, {"stage": 2, "step": 7})
    assert ckpt.checkpoint_sha256(d7b) != ckpt.checkpoint_sha256(d)  # the weights changed, so does the id


def test_rng_state_round_trip_replays_the_same_draws():
    state = ckpt.rng_state()
    json.dumps(state)  # JSON-serialisable
    a = (random.random(), np.random.rand(), torch.rand(3))
    ckpt.set_rng_state(json.loads(json.dumps(state)))
    b = (random.random(), np.random.rand(), torch.rand(3))
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2])


def test_resolve_checkpoint_refuses_other_folders(tmp_path):
    from dawn_data.errors import DawnDataError

    with pytest.raises(DawnDataError, match="not a training checkpoint"):
        ckpt.resolve_checkpoint(tmp_path)


# metrics and plots -------------------------------------------------------------------------------------
def test_metrics_file_truncates_on_resume_and_plots(tmp_path):
    log = MetricsLogger(tmp_path, total_steps=10, start_step=0, samples_per_step=4, tensorboard=False)
    for step in range(6):
        log.log(step, {"loss": 1.0 / (step + 1), "world": 0.5, "lr": 1e-3})
    log.close()
    with open(tmp_path / METRICS_FILE, "a") as f:
        f.write('{"step": 6, "loss"')  # a line cut by a kill
    assert [r["step"] for r in read_metrics(tmp_path)] == list(range(6))
    truncate_metrics(tmp_path, 3)
    assert [r["step"] for r in read_metrics(tmp_path)] == [0, 1, 2, 3]
    log = MetricsLogger(tmp_path, total_steps=10, start_step=2, samples_per_step=4, tensorboard=False)
    log.log(2, {"loss": 0.25, "world": 0.4, "lr": 1e-3})
    log.close()
    records = read_metrics(tmp_path)
    assert [r["step"] for r in records] == [0, 1, 2]
    assert records[-1]["loss"] == 0.25 and records[-1]["samples_per_s"] > 0
    series = loss_series(tmp_path)
    assert set(series) == {"loss", "world"}
    png = plot_run(tmp_path)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_plot_run_draws_a_control_in_its_loss_panel(tmp_path):
    import matplotlib.pyplot as plt

    log = MetricsLogger(tmp_path, total_steps=4, start_step=0, samples_per_step=4, tensorboard=False)
    for step in range(4):
        rec = {"reconstruction": 0.3 - 0.05 * step, "reconstruction_mean_baseline": 0.28}
        log.log(step, {"loss": 1.0, **rec})
    log.close()
    drawn = {}
    savefig = plt.Figure.savefig

    def spy(fig, *args, **kwargs):
        drawn.update({ax.get_title(): [line.get_label() for line in ax.get_lines()] for ax in fig.axes})
        return savefig(fig, *args, **kwargs)

    plt.Figure.savefig = spy
    try:
        plot_run(tmp_path)
    finally:
        plt.Figure.savefig = savefig
    assert "reconstruction_mean_baseline" not in drawn  # no panel of its own
    assert "mean-window control" in drawn["reconstruction"]


def test_tensorboard_scalars_are_written_when_tensorboard_is_installed(tmp_path, monkeypatch):
    import sys
    import types

    written = []

    class Writer:
        def __init__(self, log_dir):
            written.append(("dir", log_dir))

        def add_scalar(self, tag, value, step):
            written.append((tag, value, step))

        def close(self):
            written.append(("closed",))

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = Writer
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    log = MetricsLogger(tmp_path, total_steps=3, start_step=0, samples_per_step=2)
    log.log(0, {"loss": 0.5, "lr": 1e-4})
    log.close()
    assert written[0] == ("dir", str(tmp_path / "tensorboard"))
    assert ("train/loss", 0.5, 0) in written and ("train/lr", 1e-4, 0) in written
    assert written[-1] == ("closed",)


def test_checkpoint_identity_does_not_depend_on_the_header_order(tmp_path):
    """safetensors writes its metadata map in an arbitrary order: the identity hashes the header parsed,
    so saves of the same weights agree while a changed tensor or metadata value does not."""
    from safetensors.torch import save_file

    tensors = {"w": torch.arange(6.0).reshape(2, 3), "b": torch.ones(3)}
    metadata = {f"key{i}": str(i) for i in range(8)}
    headers, shas = set(), set()
    for i in range(12):
        d = tmp_path / f"c{i}"
        d.mkdir()
        save_file(tensors, str(d / ckpt.MODEL_FILE), metadata=metadata)
        raw = (d / ckpt.MODEL_FILE).read_bytes()
        headers.add(raw[8 : 8 + int.from_bytes(raw[:8], "little")])
        shas.add(ckpt.checkpoint_sha256(d))
    assert len(headers) > 1  # the writer really does vary the bytes
    assert len(shas) == 1
    other = tmp_path / "other"
    other.mkdir()
    save_file(tensors, str(other / ckpt.MODEL_FILE), metadata={**metadata, "key0": "changed"})
    assert ckpt.checkpoint_sha256(other) not in shas
