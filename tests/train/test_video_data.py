"""Training's clip loading (WindowDataset's clips): the right frames, one open reader per log per process,
and workers that survive a parent that has decoded video itself."""

from __future__ import annotations

import pickle

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_data.reader_pool import ReaderPool
from dawn_data.video import VideoReader
from dawn_data.window_dataset import WindowDataset, WindowLoader
from dawn_model.train.distributed import DistEnv, ShardedBatchSampler
from dawn_model.train.latent_stage import seconds
from dawn_model.train.video_data import IMAGE_MEAN, IMAGE_STD, clip_tensor


def test_clips_are_the_windows_frames_one_reader_per_log(synth_dataset):
    ds = Dataset(synth_dataset)
    windows = ds.windows(4, 4, 1)
    clips = WindowDataset(synth_dataset, 4, 4, fields=["clip"])  # stage 1's: the context clip
    with_future = WindowDataset(synth_dataset, 4, 4, fields=["clip"], delta_s={"clip": seconds(-3, 4, 2.0)})
    for i in (0, 17, windows.height - 1):
        w = windows.row(i, named=True)
        item = clips[i]
        assert item["window_id"] == w["window_id"] and int(item["index"]) == i
        clip = item["clip"].numpy()
        assert clip.shape == (4, 32, 64, 3) and clip.dtype == np.uint8
        np.testing.assert_array_equal(
            clip, ds.read_video(w["log_id"], list(range(w["first_frame"], w["anchor_frame"] + 1)))
        )
        np.testing.assert_array_equal(
            with_future[i]["clip"].numpy(),
            ds.read_video(w["log_id"], list(range(w["first_frame"], w["last_frame"] + 1))),
        )
    # one reader per log, reused across windows of that log
    assert len(clips._readers.pool) == 2
    # readers never travel with the dataset
    assert pickle.loads(pickle.dumps(clips))._readers._pool is None


def test_reader_pool_closes_the_least_recently_used(synth_dataset):
    ds = Dataset(synth_dataset)
    a, b = (ds.video_path(log) for log in ds.log_ids)
    pool = ReaderPool(max_open=1)
    first = pool.get(a)
    assert pool.get(a) is first
    pool.get(b)
    assert len(pool) == 1 and pool.get(a) is not first
    pool.close()
    assert len(pool) == 0


def test_clip_tensor_normalises_to_channels_first():
    frames = torch.full((2, 4, 8, 16, 3), 255, dtype=torch.uint8)
    frames[..., 1] = 0
    video = clip_tensor(frames)
    assert video.shape == (2, 3, 4, 8, 16) and video.dtype == torch.float32
    assert torch.allclose(video[:, 0], torch.tensor((1 - IMAGE_MEAN[0]) / IMAGE_STD[0]))
    assert torch.allclose(video[:, 1], torch.tensor(-IMAGE_MEAN[1] / IMAGE_STD[1]))


def test_workers_deliver_the_batches_of_the_main_process_after_it_decoded_video(synth_dataset):
    ds = Dataset(synth_dataset)
    data = WindowDataset(synth_dataset, 4, 4, fields=["clip"])
    data[3]  # the parent opens a reader of its own and converts frames before forking
    ds.read_video(ds.log_ids[1], [0, 1, 2])
    dropped = VideoReader(ds.video_path(ds.log_ids[0]))
    dropped.read([5])
    dropped.cycle = dropped  # garbage only the cycle collector frees: a worker must never be the one
    del dropped

    def batches(workers):
        loader = WindowLoader(  # as the training loop builds it
            data,
            batch_sampler=ShardedBatchSampler(len(data), 8, 0, DistEnv(), 5),
            num_workers=workers,
            timeout=60 if workers else 0,  # a worker stuck on inherited decoder threads fails, not hangs
        )
        return list(loader)

    serial, parallel = batches(0), batches(2)
    assert len(serial) == len(parallel) == 5
    for a, b in zip(serial, parallel):
        assert torch.equal(a["index"], b["index"]) and torch.equal(a["clip"], b["clip"])


def test_window_targets_append_history_poses_in_the_anchor_frame(synth_dataset):
    from dawn_data.targets import poses_in_frame, window_targets
    from dawn_data.windows import find_windows

    ds = Dataset(synth_dataset)
    windows, _ = find_windows(ds, 4, 4)
    features = ["ego_vx", "ego_yaw_rate"]
    plain = window_targets(ds, windows, features, 4)
    with_history = window_targets(ds, windows, features, 4, history_poses=3)
    assert plain.ego_status.shape == (windows.height, 2)
    assert with_history.ego_status.shape == (windows.height, 2 + 9)
    np.testing.assert_array_equal(with_history.ego_status[:, :2], plain.ego_status)
    np.testing.assert_array_equal(with_history.trajectory, plain.trajectory)
    frames = ds.scan_frames().collect().sort("log_id", "frame_index")
    for i in (0, windows.height // 2, windows.height - 1):
        log, anchor = windows["log_id"][i], int(windows["anchor_frame"][i])
        pose = frames.filter(frames["log_id"] == log).select("ego_x", "ego_y", "ego_yaw").to_numpy()
        want = poses_in_frame(*pose[anchor - 3 : anchor].T, *pose[anchor])  # oldest first
        np.testing.assert_allclose(with_history.ego_status[i, 2:].reshape(3, 3), want, atol=1e-4)
        # the ego drives forward: the older a pose, the further behind it lies
        assert want[0, 0] < want[1, 0] < want[2, 0] < 0
