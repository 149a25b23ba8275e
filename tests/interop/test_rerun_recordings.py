"""Rerun recordings of `dawn-data preview --rrd` and `dawn-model visualize --rrd`, read back with
rerun-sdk's own reader (rerun.chunk.RrdReader) and checked entity by entity against the data."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dawn_data.cli import app
from dawn_data.dataset import Dataset

rr_chunk = pytest.importorskip("rerun.chunk")
runner = CliRunner()
LOG = "scene-0061"


def one(rows: list[list]) -> list:
    """The single instance of each row of a component that is logged one at a time."""
    assert all(len(r) == 1 for r in rows)
    return [r[0] for r in rows]


def bars(entity: dict[str, list]) -> np.ndarray:
    """The values of a BarChart entity, one row per logged chart."""
    return np.array([t["buffer"] for t in one(entity["BarChart:values"])])


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> component column -> values, one per row, in time order (static rows first)."""
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    chunks = list(rr_chunk.RrdReader(path).store().stream())
    for chunk in sorted(chunks, key=lambda c: not c.is_static):
        batch = chunk.to_record_batch()
        order = range(batch.num_rows)
        for timeline in ("frame", "window"):
            if timeline in batch.schema.names:
                order = np.argsort(batch.column(timeline).to_numpy(), kind="stable")
        for name in batch.schema.names:
            if ":" in name or name in ("frame", "time", "window"):
                values = batch.column(name).to_pylist()
                out[chunk.entity_path][name] += [values[i] for i in order]
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rrd")
    assert (
        runner.invoke(
            app, ["synth", "nuscenes", "--out", str(root / "raw"), "--logs", "2", "--seconds", "6"]
        ).exit_code
        == 0
    )
    result = runner.invoke(
        app,
        ["convert", "nuscenes", "--src", str(root / "raw"), "--out", str(root / "ds"), "--size", "64x32"],
    )
    assert result.exit_code == 0, result.output
    assert runner.invoke(app, ["index", str(root / "ds"), "--history", "4", "--future", "4"]).exit_code == 0
    return root / "ds"


def test_preview_rrd_holds_the_log_over_time(dataset, tmp_path):
    out = tmp_path / "log.rrd"
    result = runner.invoke(app, ["preview", str(dataset), "--log", LOG, "--rrd", str(out)])
    assert result.exit_code == 0, result.output
    assert not list(tmp_path.glob(".*.tmp"))
    ds = Dataset(dataset)
    frames = ds.frames(log_id=LOG).sort("frame_index")
    n = frames.height
    rec = read_rrd(out)
    assert {
        "/world",
        "/world/ego",
        "/world/ego/box",
        "/world/ego/camera",
        "/world/ego/future",
        "/world/ego_path",
        "/world/agents",
        "/world/map/drivable_area",
        "/ego/speed",
    } <= set(rec)

    pose = frames.select("ego_x", "ego_y", "ego_z", "ego_yaw").to_numpy()
    origin = pose[0, :3]
    ego = rec["/world/ego"]
    assert ego["frame"] == list(range(n))
    np.testing.assert_allclose(np.array(one(ego["Transform3D:translation"])), pose[:, :3] - origin, atol=1e-4)
    angles = [a["angle"] for a in one(ego["Transform3D:rotation_axis_angle"])]
    np.testing.assert_allclose(np.ravel(angles), pose[:, 3], atol=1e-6)

    camera = rec["/world/ego/camera"]
    assert bytes(one(camera["AssetVideo:blob"])[0]) == ds.video_path(LOG).read_bytes()
    assert one(camera["VideoFrameReference:timestamp"]) == [int(k * 1e9 / ds.fps) for k in range(n)]
    K = np.ravel(one(camera["Pinhole:image_from_camera"])[0])
    np.testing.assert_allclose(K, ds.camera(LOG)[0].T.ravel())  # column-major
    assert one(camera["Pinhole:resolution"])[0] == [64, 32]

    agents = rec["/world/agents"]
    with_agents = [k for k in range(n) if frames["agents"][k] is not None]
    assert agents["frame"] == with_agents and len(with_agents) == n
    for k in (0, n - 1):
        truth = frames["agents"][k].to_list()
        centers = np.array(agents["Boxes3D:centers"][k])
        np.testing.assert_allclose(
            centers, np.array([[a["x"], a["y"], a["z"]] for a in truth]) - origin, atol=1e-4
        )
        assert agents["Boxes3D:labels"][k] == [a["category"] for a in truth]

    rings = sum(1 + len(g.interiors) for p in ds.map_polygons(LOG) for g in getattr(p, "geoms", [p]))
    assert len(rec["/world/map/drivable_area"]["LineStrips3D:strips"][0]) == rings > 0
    assert len(rec["/world/ego_path"]["LineStrips3D:strips"][0][0]) == n
    future = rec["/world/ego/future"]["LineStrips3D:strips"]
    assert [len(s[0]) for s in future] == [1 + min(8, n - 1 - k) for k in range(n)]
    speed = frames["ego_vx"].to_numpy()
    assert rec["/ego/speed"]["frame"] == [k for k in range(n) if not np.isnan(speed[k])]


def test_preview_needs_an_output_and_an_rrd_name(dataset, tmp_path):
    result = runner.invoke(app, ["preview", str(dataset), "--log", LOG])
    assert result.exit_code == 2
    result = runner.invoke(app, ["preview", str(dataset), "--log", LOG, "--rrd", str(tmp_path / "x.mp4")])
    assert result.exit_code == 1 and "x.mp4" in result.output and ".rrd" in result.output
    assert not list(tmp_path.iterdir())


def test_visualize_rrd_has_every_round(dataset, tmp_path):
    import torch

    from dawn_model.config import load_pipeline
    from dawn_model.dawn import DAWN
    from dawn_model.evaluate import encode_windows, eval_windows
    from dawn_model.visualize import write_rounds_rrd
    from tests.fixtures.model_support import one_torch_thread
    from tests.fixtures.training import TINY

    torch.manual_seed(0)
    model = DAWN(load_pipeline(TINY).model).eval()
    cfg = model.cfg
    with one_torch_thread():
        windows = eval_windows(Dataset(dataset), model, ["train", "val"], limit=3, with_train=False)
        z, c = encode_windows(model, windows)
        out = write_rounds_rrd(windows, model, z, c, tmp_path / "rounds.rrd", seed=0, rounds=2)
    rec = read_rrd(out)
    n, m, h = len(windows), cfg.denoiser.modes, cfg.trajectory.poses
    rounds = [f"/world/rounds/{k}" for k in range(3)]  # a_0 (the proposal), a_1, a_2
    assert set(rounds) | {
        "/world/plan",
        "/world/recorded_future",
        "/world/agents",
        "/world/ego/camera",
    } <= set(rec)
    for k, entity in enumerate(rounds):
        strips = rec[entity]["LineStrips3D:strips"]
        assert rec[entity]["window"] == list(range(n))
        assert [len(s) for s in strips] == [m] * n and all(len(p) == h + 1 for s in strips for p in s)
        probs = bars(rec[f"/scores/round_{k}"])
        assert probs.shape == (n, m) and np.allclose(probs.sum(axis=1), 1, atol=1e-4)
        assert len(rec[f"/metrics/final_l2/round_{k}"]["Scalars:scalars"]) == n
    plan_probs = bars(rec["/scores/plan"])
    # The plan is decoded from the last round's states: its scores are that round's.
    np.testing.assert_allclose(plan_probs, bars(rec["/scores/round_2"]), atol=1e-5)
    for i, scene in enumerate(windows.scenes):
        recorded = np.array(rec["/world/recorded_future"]["LineStrips3D:strips"][i][0])
        np.testing.assert_allclose(recorded[1:, :2], scene.future[:h, :2], atol=1e-5)
        assert np.allclose(recorded[0], [0, 0, 0.05])
        assert len(rec["/world/agents"]["Boxes3D:centers"][i]) == len(scene.agents[0])
    assert len(rec["/world/ego/camera"]["EncodedImage:blob"]) == n
    text = one(rec["/window"]["TextDocument:text"])
    assert [t.split()[0] for t in text] == [s.window_id for s in windows.scenes]
