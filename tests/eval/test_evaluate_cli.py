"""dawn-model eval / ablate / visualize / plan on a tiny DAWN trained through all four stages."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dawn_model.cli import app
from tests.fixtures.training import TINY, one_thread

runner = CliRunner()


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    """(dataset, stage-4 run) of the tiny model with 8 poses and 12 future frames, a few steps per stage."""
    from dawn_data.convert import ConvertOptions, convert
    from dawn_data.dataset import Dataset
    from dawn_data.synth import get_writer
    from dawn_data.windows import build_index
    from dawn_model.train.cache_latents import build_cache
    from dawn_model.train.cli import run_stage

    root = tmp_path_factory.mktemp("evaluate")
    get_writer("nuscenes")(root / "src", logs=2, seconds=10.0, seed=3)  # scene-0061 (train), scene-0103 (val)
    convert("nuscenes", root / "src", root / "ds", options=ConvertOptions(width=64, height=32))
    build_index(Dataset(root / "ds"), 4, 12, 1)
    pipeline = root / "tiny8.toml"
    text = (
        TINY.read_text(encoding="utf-8")
        .replace("future = 4\n", "future = 12\n")
        .replace("poses = 4\n", "poses = 8\n")
    )
    pipeline.write_text(text, encoding="utf-8")
    with one_thread():
        kw = {"pipeline": pipeline, "workers": 0, "split": "all", "max_steps": 2}
        run_stage(1, data=root / "ds", out=root / "s1", **kw)
        build_cache(root / "ds", root / "s1", "encoder", root / "c1", dtype="fp32", progress=False)
        run_stage(2, cache=root / "c1", out=root / "s2", **kw)
        build_cache(root / "ds", root / "s2", "resampler", root / "c2", dtype="fp32", progress=False)
        run_stage(3, cache=root / "c2", out=root / "s3", **kw)
        run_stage(4, cache=root / "c2", init=root / "s3", out=root / "s4", **kw)
    return root / "ds", root / "s4"


def invoke(*args) -> str:
    with one_thread():
        result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize("protocol,metric", [("navsim", "PDMS"), ("nuscenes", "uniad/L2@3s")])
def test_eval_reports_model_and_baselines(trained, tmp_path, protocol, metric):
    data, run = trained
    invoke(
        "eval",
        "--checkpoint",
        run,
        "--data",
        data,
        "--protocol",
        protocol,
        "--out",
        tmp_path / "r",
        "--mlp-epochs",
        20,
        "--split",
        "val",
    )
    report = json.loads((tmp_path / "r.json").read_text())
    rows = report["results"]
    assert set(rows) == {
        "DAWN (K=1, T_w=2 s)",
        "DAWN proposal only (K=0)",
        "Constant velocity",
        "Ego-status MLP",
    }
    for name, row in rows.items():
        assert np.isfinite(row[metric]), name
    assert rows["DAWN (K=1, T_w=2 s)"]["Lat. (ms)"] > 0
    assert (tmp_path / "r.md").read_text().count("\n| ") == 5  # header + 4 methods
    assert report["meta"]["solver_steps"] == {"proposal": 3, "refinement": 3}  # refine_steps unset
    if protocol == "navsim":
        assert report["title"] == "PDMS (re-implementation, NAVSIM v1.1)"
        assert 0 <= rows["Constant velocity"]["PDMS"] <= 100


def test_eval_refuses_refine_steps_for_refinements_from_the_anchors(trained, tmp_path):
    data, run = trained
    args = ["eval", "--checkpoint", run, "--data", data, "--protocol", "navsim", "--refine-steps", 2]
    with one_thread():
        result = runner.invoke(app, [str(a) for a in [*args, "--out", tmp_path / "r"]])
    assert result.exit_code == 1 and "refine_start" in result.output, result.output
    assert not (tmp_path / "r.json").exists()


def test_eval_nuscenes_collision_modes_side_by_side_and_partial_futures(trained, tmp_path):
    import polars as pl

    from dawn_data.dataset import Dataset

    data, run = trained
    common = ["eval", "--checkpoint", run, "--data", data, "--protocol", "nuscenes", "--mlp-epochs", 5]
    text = invoke(*common, "--split", "val", "--out", tmp_path / "r", "--collision", "geometric,uniad")
    report = json.loads((tmp_path / "r.json").read_text())
    invoke(
        *common,
        "--split",
        "val",
        "--out",
        tmp_path / "u",
        "--collision",
        "uniad",
        "--partial-futures",
        "uniad",
    )
    masked = json.loads((tmp_path / "u.json").read_text())
    # the val log's anchors 3 .. n - 1 have their 4 history frames; 3 .. n - 7 all 6 future poses
    frames = Dataset(data).scan_frames().select("log_id").collect()
    val = Dataset(data).logs.filter(pl.col("split") == "val")["log_id"].to_list()
    n = frames.filter(pl.col("log_id").is_in(val)).height
    kept = {"drop": n - 9, "uniad": n - 3}
    assert report["meta"]["samples_kept"] == kept and masked["meta"]["samples_kept"] == kept
    assert (
        report["meta"]["collision"] == ["geometric", "uniad"] and report["meta"]["partial_futures"] == "drop"
    )
    assert "collision: geometric, uniad; partial futures: drop" in report["title"]
    assert "collision: uniad; partial futures: uniad" in masked["title"]
    for name, row in report["results"].items():
        assert row["samples"] == kept["drop"], name
        assert (
            masked["results"][name]["samples"] == kept["uniad"]
            and masked["results"][name]["missing_steps"] > 0
        )
        for h in ("1s", "2s", "3s", "avg"):
            assert 0 <= row[f"uniad/Col@{h}"] <= 100 and 0 <= row[f"uniad/Col@{h} [uniad]"] <= 100
    assert "uniad/Col@3s [geometric]" in text and "uniad/Col@3s [uniad]" in text  # both modes named
    assert f"drop keeps those with all 6 future poses: {kept['drop']}" in text


@pytest.mark.parametrize(
    "extra",
    [["--collision", "vad"], ["--collision", "uniad,uniad"], ["--partial-futures", "keep"]],
)
def test_eval_rejects_bad_nuscenes_options(trained, tmp_path, extra):
    data, run = trained
    for protocol in ("nuscenes", "navsim"):
        with one_thread():
            result = runner.invoke(
                app, ["eval", "--checkpoint", str(run), "--data", str(data), "--protocol", protocol, *extra]
            )
        assert result.exit_code == 2, result.output
    with one_thread():
        result = runner.invoke(
            app,
            [
                "eval",
                "--checkpoint",
                str(run),
                "--data",
                str(data),
                "--protocol",
                "navsim",
                "--collision",
                "uniad",
            ],
        )
    message = " ".join(result.output.replace("│", " ").split())  # the usage box wraps its lines
    assert result.exit_code == 2 and "apply to --protocol nuscenes" in message


def test_eval_switches_change_the_plans(trained, tmp_path):
    data, run = trained
    outs = {}
    for name, extra in {"full": [], "w2a": ["--ablate", "world-to-action"], "k3": ["--rounds", 3]}.items():
        invoke(
            "eval",
            "--checkpoint",
            run,
            "--data",
            data,
            "--protocol",
            "nuscenes",
            "--out",
            tmp_path / name,
            "--mlp-epochs",
            5,
            "--split",
            "val",
            *extra,
        )
        outs[name] = json.loads((tmp_path / f"{name}.json").read_text())["results"]
    assert "DAWN (K=1, T_w=2 s, w/o world->action)" in outs["w2a"]
    assert "DAWN (K=3, T_w=2 s)" in outs["k3"]
    full = outs["full"]["DAWN (K=1, T_w=2 s)"]["uniad/L2@3s"]
    assert outs["w2a"]["DAWN (K=1, T_w=2 s, w/o world->action)"]["uniad/L2@3s"] != full
    # the proposal does not depend on the refinement switches
    prop = "DAWN proposal only (K=0)"
    assert outs["w2a"][prop]["uniad/L2@3s"] == pytest.approx(outs["full"][prop]["uniad/L2@3s"])


def test_ablate_without_training_scores_labelled_inference_time_switches(trained, tmp_path):
    data, run = trained
    text = invoke(
        "ablate", "--checkpoint", run, "--data", data, "--out", tmp_path, "--max-rounds", 2, "--split", "val"
    )
    tables = json.loads((tmp_path / "ablation.json").read_text())
    assert tables["kind"] == "inference-time switches"
    assert list(tables["rounds"]) == ["0", "1", "2"]
    assert list(tables["rollout"]) == ["0s", "1s", "2s"]  # the tiny model's horizon is 2 s
    assert set(tables["coupling"]) == {"DAWN", "w/o World -> Action", "w/o Action -> World"}
    for row in tables["rounds"].values():
        assert 0 <= row["PDMS"] <= 100 and row["Lat. (ms)"] > 0
    # T_w = 0 is the proposal only, as K = 0 is
    assert tables["rollout"]["0s"]["PDMS"] == tables["rounds"]["0"]["PDMS"]
    assert "Inference-time switches of one model trained with everything on" in text
    assert "| # Rounds | NC | DAC | EP | C | TTC | PDMS | Lat. (ms) |" in text
    assert "w/o Int." not in text  # needs a model trained without interaction: ablate --train
    assert (tmp_path / "rounds.png").stat().st_size > 5000
    result = runner.invoke(app, ["ablate", "--data", str(data), "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--checkpoint" in result.output


def test_visualize_and_plan(trained, tmp_path):
    data, run = trained
    out = invoke(
        "visualize",
        "--checkpoint",
        run,
        "--data",
        data,
        "--out",
        tmp_path,
        "--windows",
        2,
        "--split",
        "val",
        "--limit",
        4,
        *(["--rrd", tmp_path / "rounds.rrd"] if importlib.util.find_spec("rerun") else []),
    )
    assert "windows.png" in out and (tmp_path / "rounds.png").exists()
    if importlib.util.find_spec("rerun"):  # tests/interop/test_rerun_recordings.py checks the content
        from rerun.chunk import RrdReader

        entities = {c.entity_path for c in RrdReader(tmp_path / "rounds.rrd").store().stream()}
        assert {"/world/rounds/0", "/world/rounds/1", "/world/plan", "/world/recorded_future"} <= entities
    pngs = sorted(tmp_path.glob("window-*.png"))
    assert len(pngs) == 2
    import cv2

    panel = cv2.imread(str(pngs[0]))
    assert panel.shape[1] == 512 + panel.shape[0]  # front view upscaled to 512 wide + a square BEV
    window = "scene-0103/00003"
    plan = json.loads(invoke("plan", "--checkpoint", run, "--data", data, "--window", window))
    assert np.asarray(plan["trajectory"]).shape == (8, 3) and np.asarray(plan["modes"]).shape == (3, 8, 3)
    assert sum(plan["scores"]) == pytest.approx(1.0, abs=1e-3)
    prompt = tmp_path / "prompt.json"
    prompt.write_text(json.dumps(plan["recorded"]))
    refined = json.loads(
        invoke("plan", "--checkpoint", run, "--data", data, "--window", window, "--prompt-trajectory", prompt)
    )
    assert refined["trajectory"] != plan["trajectory"]
    bad = tmp_path / "bad.json"
    bad.write_text("[[1, 2]]")
    with one_thread():
        result = runner.invoke(
            app,
            [
                "plan",
                "--checkpoint",
                str(run),
                "--data",
                str(data),
                "--window",
                window,
                "--prompt-trajectory",
                str(bad),
            ],
        )
    assert result.exit_code == 1 and "bad.json" in result.output


def test_visualize_draws_the_windows_asked_for(trained, tmp_path):
    data, run = trained
    asked = ["scene-0103/00005", "scene-0103/00003"]
    args = ["visualize", "--checkpoint", run, "--data", data, "--out", tmp_path, "--no-rounds-plot"]
    invoke(*args, "--split", "val", *[a for w in asked for a in ("--window", w)])
    drawn = sorted(p.name for p in tmp_path.glob("window-*.png"))
    assert drawn == sorted(f"window-{w.replace('/', '-')}.png" for w in asked)
    with one_thread():
        train_window = ("--window", "scene-0061/00003", "--split", "val")
        missing = runner.invoke(app, [str(a) for a in (*args, *train_window)])
        plain = runner.invoke(app, [str(a) for a in (*args, "--family", "light")])
    assert missing.exit_code == 1 and "scene-0061/00003" in missing.output  # a train window, not in val
    assert plain.exit_code == 1 and "light" in plain.output  # nuScenes frames hold no scenario family
