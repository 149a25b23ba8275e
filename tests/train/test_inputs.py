"""DAWN's training batches are `WindowDataset`'s items: the clips of stage 1, and the conditions and targets
of stages 2-4 next to the cached latents of the same windows, batch for batch as the loop loads them."""

from __future__ import annotations

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_data.latent_cache import LatentCache
from dawn_data.window_dataset import WindowDataset, WindowLoader, collate
from dawn_model.config import load_pipeline
from dawn_model.train.cli import build_task
from dawn_model.train.distributed import DistEnv, ShardedBatchSampler
from dawn_model.train.latent_stage import seconds
from tests.fixtures.training import TINY


def _batches(task, steps: int, env: DistEnv = DistEnv()):
    """The first batches of a task, loaded as the training loop loads them."""
    cfg = load_pipeline(TINY).stage(task.stage)
    sampler = ShardedBatchSampler(len(task.dataset), cfg.batch_size, cfg.seed, env, steps)
    return list(WindowLoader(task.dataset, batch_sampler=sampler, collate_fn=task.collate, num_workers=2))


def test_stage1_batches_are_the_window_clips(synth_dataset):
    task = build_task(1, load_pipeline(TINY), synth_dataset, None, None, 2, "all")
    ds = Dataset(synth_dataset)
    user = WindowDataset(synth_dataset, history=4, future=4, fields=["clip"])
    for batch in _batches(task, 3):
        assert batch["clip"].dtype == torch.uint8 and batch["clip"].shape == (8, 4, 32, 64, 3)
        mine = collate([user[int(i)] for i in batch["index"]])
        assert batch["window_id"] == mine["window_id"]
        assert torch.equal(batch["clip"], mine["clip"])
        log, anchor = batch["window_id"][0].split("/")
        first = ds.read_video(log, list(range(int(anchor) - 3, int(anchor) + 1)))
        np.testing.assert_array_equal(batch["clip"][0].numpy(), first)


def test_stage4_batches_are_window_items_beside_their_cached_latents(resampler_cache, stage3_run):
    pipeline = load_pipeline(TINY)
    cond = pipeline.model.conditioning
    cache = LatentCache(resampler_cache)
    user = WindowDataset(
        cache.dataset_path,
        history=4,
        future=4,
        fields=["ego_status", "command", "future_poses"],
        delta_s={"future_poses": seconds(1, pipeline.data.poses, 2.0)},
        ego_features=cond.ego_features,
        history_poses=cond.history_poses,
    )
    for env in (DistEnv(), DistEnv(rank=1, world_size=2)):
        task = build_task(4, pipeline, None, resampler_cache, stage3_run, 2, "all")
        for batch in _batches(task, 2, env):
            ids = batch["window_id"]
            mine = collate([user[user.window_ids.index(w)] for w in ids])
            for key in ("ego_status", "command", "future_poses"):
                assert torch.equal(batch[key].nan_to_num(-9.0), mine[key].nan_to_num(-9.0)), key
            assert batch["future_poses"].shape == (8, pipeline.data.poses, 3)
            rows = cache.positions_of(ids)
            for name in ("z", "z_target"):
                np.testing.assert_array_equal(batch[name].numpy(), cache.read(name, rows))
            # what the objective receives: the same tensors, the planning target under its own name
            inputs = task.inputs(batch, 0, DistEnv(), 0)
            assert torch.equal(inputs["trajectory"], batch["future_poses"])
            assert torch.equal(inputs["z"], batch["z"])
