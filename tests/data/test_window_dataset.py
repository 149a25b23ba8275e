"""WindowDataset: fields against independent reads of the dataset, seconds-based offsets, no use of
the future beyond the targets, fork-safe loading with 2 workers, and the README's training loop."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
import torch

from dawn_data.dataset import Dataset
from dawn_data.video import VideoReader
from dawn_data.window_dataset import FIELDS, WindowDataset, WindowLoader, collate

ALL = list(FIELDS)


def repo_root() -> Path:
    here = Path(__file__).resolve().parent
    while not (here / "README.md").exists():
        here = here.parent
    return here


def frames_of(ds: Dataset, log_id: str) -> pl.DataFrame:
    return ds.frames(log_id=log_id).sort("frame_index")


def local(x, y, ox, oy, oyaw):
    """Independent rotation into the ego frame (x forward, y left)."""
    dx, dy = x - ox, y - oy
    return np.cos(oyaw) * dx + np.sin(oyaw) * dy, -np.sin(oyaw) * dx + np.cos(oyaw) * dy


def test_fields_shapes_and_values(small_navsim):
    wd = WindowDataset(small_navsim, fields=ALL, history_poses=3)
    ds = Dataset(small_navsim)
    assert len(wd) == 36  # 4 logs of 24 frames: anchors 3..11
    item = wd[5]
    log_id, anchor = item["window_id"].split("/")[0], int(item["window_id"].split("/")[1])
    assert item["clip"].dtype == torch.uint8 and item["clip"].shape == (4, 64, 128, 3)
    np.testing.assert_array_equal(
        item["clip"].numpy(), ds.read_video(log_id, list(range(anchor - 3, anchor + 1)))
    )

    f = frames_of(ds, log_id)
    ego = f.select("ego_x", "ego_y", "ego_yaw").to_numpy()
    ox, oy, oyaw = ego[anchor]
    fx, fy = local(ego[anchor + 1 : anchor + 13, 0], ego[anchor + 1 : anchor + 13, 1], ox, oy, oyaw)
    fut = item["future_poses"].numpy()
    assert fut.shape == (12, 3) and fut.dtype == np.float32
    np.testing.assert_allclose(fut[:, 0], fx, atol=1e-4)
    np.testing.assert_allclose(fut[:, 1], fy, atol=1e-4)
    hist = item["history_poses"].numpy()
    assert hist.shape == (4, 3)
    np.testing.assert_allclose(hist[-1], 0.0, atol=1e-6)
    hx, _ = local(ego[anchor - 3 : anchor + 1, 0], ego[anchor - 3 : anchor + 1, 1], ox, oy, oyaw)
    np.testing.assert_allclose(hist[:, 0], hx, atol=1e-4)

    # ego status: the model's default features at the anchor, then the 3 past poses (training's layout)
    status = item["ego_status"].numpy()
    feats = f.row(anchor, named=True)
    np.testing.assert_allclose(
        status[:5], [feats[c] for c in ("ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_yaw_rate")], rtol=1e-5
    )
    np.testing.assert_allclose(status[5:].reshape(3, 3), hist[:3], atol=1e-4)
    assert int(item["command"]) == feats["driving_command"]


def test_agents_are_the_nearest_boxes_in_the_anchor_frame(small_navsim):
    wd = WindowDataset(small_navsim, fields=["agents"], max_agents=4, agent_radius_m=60.0)
    ds = Dataset(small_navsim)
    for i in (0, 20):
        item = wd[i]
        log_id, anchor = item["window_id"].split("/")[0], int(item["window_id"].split("/")[1])
        row = frames_of(ds, log_id).row(anchor, named=True)
        boxes = np.array([[a["x"], a["y"], a["length"]] for a in row["agents"] or []]).reshape(-1, 3)
        lx, ly = local(boxes[:, 0], boxes[:, 1], row["ego_x"], row["ego_y"], row["ego_yaw"])
        dist = np.hypot(lx, ly)
        near = np.argsort(dist)[: (dist <= 60.0).sum()][:4]
        mask = item["agents_mask"].numpy()
        assert mask.sum() == len(near) and mask[: len(near)].all() and not mask[len(near) :].any()
        got = item["agents"].numpy()[mask]
        np.testing.assert_allclose(got[:, 0], lx[near], atol=1e-3)
        np.testing.assert_allclose(got[:, 1], ly[near], atol=1e-3)
        np.testing.assert_allclose(got[:, 3], boxes[near, 2], atol=1e-4)  # length
        assert (item["agents"].numpy()[~mask] == 0).all()


def test_bev_raster_matches_the_polygons(small_navsim):
    wd = WindowDataset(small_navsim, fields=["bev"], bev_range_m=20.0, bev_resolution_m=0.5)
    ds = Dataset(small_navsim)
    item = wd[7]
    log_id, anchor = item["window_id"].split("/")[0], int(item["window_id"].split("/")[1])
    bev = item["bev"].numpy()
    assert bev.shape == (3, 80, 80) and bev.dtype == np.uint8
    row = frames_of(ds, log_id).row(anchor, named=True)
    area = shapely.union_all(ds.map_polygons(log_id, "drivable_area"))
    # cell (i, j) centre in the anchor frame, then in the global frame
    i, j = np.meshgrid(np.arange(80), np.arange(80), indexing="ij")
    x, y = 20.0 - (i + 0.5) * 0.5, 20.0 - (j + 0.5) * 0.5
    c, s = np.cos(row["ego_yaw"]), np.sin(row["ego_yaw"])
    gx, gy = row["ego_x"] + c * x - s * y, row["ego_y"] + s * x + c * y
    points = shapely.points(gx, gy)
    inside = shapely.contains(area, points)
    # cells whose centre lies within half a cell of the boundary may go either way
    clear = shapely.distance(area.boundary, points) > 0.5 * 0.5 * np.sqrt(2)
    assert inside.any() and (~inside).any()
    assert inside[40, 40]  # the ego drives on the drivable area
    np.testing.assert_array_equal(bev[0][clear], inside[clear].astype(np.uint8))


def test_seconds_offsets(small_navsim):
    base = WindowDataset(small_navsim, fields=["clip", "future_poses"])
    picked = WindowDataset(
        small_navsim,
        fields=["clip", "future_poses"],
        delta_s={"clip": [-1.5, -0.5, 0.0], "future_poses": [1.0, 6.0]},
    )
    assert picked.offsets == {"clip": [-3, -1, 0], "history_poses": [-3, -2, -1, 0], "future_poses": [2, 12]}
    a, b = base[3], picked[3]
    np.testing.assert_array_equal(b["clip"].numpy(), a["clip"].numpy()[[0, 2, 3]])
    np.testing.assert_array_equal(b["future_poses"].numpy(), a["future_poses"].numpy()[[1, 11]])
    with pytest.raises(ValueError, match="not on a frame"):
        WindowDataset(small_navsim, delta_s={"clip": [-0.3]})
    with pytest.raises(ValueError, match="outside the window"):
        WindowDataset(small_navsim, delta_s={"future_poses": [6.5]})
    with pytest.raises(ValueError, match="unknown fields"):
        WindowDataset(small_navsim, fields=["lidar"])


def test_split_selects_windows(small_navsim):
    train = WindowDataset(small_navsim, split="train", fields=["command"])
    test = WindowDataset(small_navsim, split="test", fields=["command"])
    assert len(train) + len(test) == 36 and len(test) == 9
    assert not set(train.log_ids) & set(test.log_ids)


def test_nothing_but_the_targets_sees_the_future(small_navsim, tmp_path):
    """Rewrite one log's frames after an anchor (poses, dynamics, boxes, commands): every field but the
    future poses must stay the same for the window of that anchor."""
    cut = tmp_path / "cut"
    shutil.copytree(small_navsim, cut)
    ds = Dataset(cut)
    log_id, anchor = ds.log_ids[1], 6
    for path in ds.frames_files:
        table = pq.read_table(path)
        df = pl.from_arrow(table)
        after = (pl.col("log_id") == log_id) & (pl.col("frame_index") > anchor)
        changed = df.with_columns(
            [
                pl.when(after).then(pl.col(c) + 37.0).otherwise(pl.col(c)).alias(c)
                for c in ("ego_x", "ego_y", "ego_yaw")
            ]
            + [
                pl.when(after).then(pl.col(c) * -3.0).otherwise(pl.col(c)).alias(c)
                for c in ("ego_vx", "ego_ax")
            ]
            + [
                pl.when(after)
                .then(pl.lit(0, pl.Int8))
                .otherwise(pl.col("driving_command"))
                .alias("driving_command")
            ]
            + [pl.when(after).then(None).otherwise(pl.col("agents")).alias("agents")]
        )
        pq.write_table(
            pa.Table.from_batches(changed.to_arrow().cast(table.schema).to_batches(), table.schema), path
        )
    window = f"{log_id}/{anchor:05d}"
    orig = WindowDataset(small_navsim, fields=ALL, history_poses=3)
    after = WindowDataset(cut, fields=ALL, history_poses=3)
    a, b = orig[orig.window_ids.index(window)], after[after.window_ids.index(window)]
    for key in ("clip", "ego_status", "command", "history_poses", "agents", "agents_mask", "bev"):
        assert (
            torch.equal(a[key].nan_to_num(), b[key].nan_to_num())
            if a[key].is_floating_point()
            else torch.equal(a[key], b[key])
        ), key
    assert not torch.allclose(a["future_poses"], b["future_poses"])


def test_loader_with_two_workers_after_reads_in_the_parent(small_navsim):
    wd = WindowDataset(small_navsim, fields=ALL)
    # the parent decodes first (its own reader pool and video scaler), then forks its workers
    expected = {i: wd[i] for i in range(len(wd))}
    Dataset(small_navsim).read_video(wd.log_ids[0], [0, 1])
    loader = WindowLoader(
        wd, batch_size=5, shuffle=True, num_workers=2, generator=torch.Generator().manual_seed(0)
    )
    for _ in range(2):
        seen = []
        for batch in loader:
            assert batch["clip"].shape[1:] == (4, 64, 128, 3) and batch["agents_mask"].dtype == torch.bool
            for k, i in enumerate(batch["index"].tolist()):
                seen.append(i)
                assert batch["window_id"][k] == wd.window_ids[i]
                for key in ("clip", "future_poses", "agents", "bev"):
                    assert torch.equal(batch[key][k], expected[i][key]), key
        assert sorted(seen) == list(range(len(wd)))


class _DecoderThreads(torch.utils.data.Dataset):
    """Each item: the thread count a decoder opened by the reading process gets."""

    def __init__(self, video) -> None:
        self.video = video

    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> dict:
        with VideoReader(self.video) as reader:
            return {"threads": torch.tensor(reader._stream.thread_count)}


def test_loader_workers_decode_on_one_thread(small_navsim):
    ds = Dataset(small_navsim)
    video = ds.video_path(ds.log_ids[0])
    here = _DecoderThreads(video)[0]["threads"].item()
    loader = WindowLoader(_DecoderThreads(video), batch_size=1, num_workers=2)
    assert [batch["threads"].item() for batch in loader] == [1, 1]
    assert _DecoderThreads(video)[0]["threads"].item() == here == 0  # this process keeps the codec's


def test_collate_stacks_tensors_and_lists_strings(small_navsim):
    wd = WindowDataset(small_navsim, fields=["future_poses", "command"])
    batch = collate([wd[0], wd[1]])
    assert batch["future_poses"].shape == (2, 12, 3) and batch["command"].shape == (2,)
    assert batch["window_id"] == [wd.window_ids[0], wd.window_ids[1]]


def test_readme_training_loop_runs(small_navsim, tmp_path):
    readme = (repo_root() / "README.md").read_text(encoding="utf-8")
    block = re.search(r"<!-- window-dataset-example -->\n```python\n(.*?)```", readme, re.S)
    assert block, "README lost its WindowDataset example"
    code = block.group(1)
    assert code.count("\n") <= 14 and "num_workers=2" in code
    script = tmp_path / "example.py"
    script.write_text(code.replace('"data/navsim"', repr(str(small_navsim))), encoding="utf-8")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    losses = [float(m) for m in re.findall(r"^step \d+: L1 ([0-9.]+)$", proc.stdout, re.M)]
    train_windows = len(WindowDataset(small_navsim, split="train", fields=["command"]))
    assert len(losses) == -(-train_windows // 8) and all(np.isfinite(losses))


def test_conversion_never_imports_torch(tmp_path):
    """synth + convert + index + validate with torch made unimportable."""
    code = (
        "import sys\n"
        "sys.modules['torch'] = None\n"  # any `import torch` now raises ImportError
        "from typer.testing import CliRunner\n"
        "from dawn_data.cli import app\n"
        f"root = {str(tmp_path)!r}\n"
        "for args in (['synth', 'navsim', '--out', root + '/raw', '--logs', '1', '--seconds', '9'],\n"
        "             ['convert', 'navsim', '--src', root + '/raw', '--out', root + '/data',\n"
        "              '--size', '64x32'],\n"
        "             ['index', root + '/data'], ['validate', root + '/data']):\n"
        "    r = CliRunner().invoke(app, args)\n"
        "    assert r.exit_code == 0, (args, r.output, r.exception)\n"
        "import dawn_data.dataset, dawn_data.windows, dawn_data.info, dawn_data.targets\n"
        "import dawn_data.anchor_frame, dawn_data.reader_pool\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stdout + proc.stderr
