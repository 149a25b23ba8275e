"""`dawn-model ablate --train` on the tiny pipeline: one trained model per row, shared rows trained once,
each variant built and started as its definition says, and a second run that trains nothing."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dawn_model.ablate import trained_tables, unique_variants
from dawn_model.config import load_pipeline, pipeline_from_dict
from dawn_model.train import checkpoint as ckpt
from tests.fixtures.training import one_thread, tiny_pipeline_text

ARGS = ("--rounds", "1,2", "--horizons", "0,1,2", "--tokens", "4,8", "--epochs", "1", "--limit", "6")


def _run(pipeline: Path, data: Path, out: Path, jobs: int = 1, extra: tuple[str, ...] = ()) -> None:
    from dawn_model.cli import app

    with one_thread():
        result = CliRunner().invoke(
            app,
            ["ablate", "--train", "--pipeline", str(pipeline), "--data", str(data), "--out", str(out)]
            + [*ARGS, "--split", "val", "--jobs", str(jobs), *extra],
        )
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def ablation(tmp_path_factory, synth_dataset) -> tuple[Path, Path, Path, dict, float]:
    """(pipeline, dataset, output folder, ablation.json, seconds) of one run over every table: the tiny
    model with 8 poses (4 s, what PDMS scores) on the synthetic corpus indexed with 12 future frames."""
    from dawn_data.dataset import Dataset
    from dawn_data.windows import build_index

    root = tmp_path_factory.mktemp("ablate")
    data = root / "ds"
    shutil.copytree(synth_dataset, data)
    build_index(Dataset(data), 4, 12, 1)
    pipeline = root / "tiny8.toml"
    short = {"epochs": 2, "warmup_epochs": 1}
    text = tiny_pipeline_text(stage1=short, stage2=short, stage3=short)
    pipeline.write_text(text.replace("future = 4\n", "future = 12\n").replace("poses = 4\n", "poses = 8\n"))
    start = time.perf_counter()
    _run(pipeline, data, root / "out", jobs=2)  # the variants in two worker processes
    doc = json.loads((root / "out" / "ablation.json").read_text())
    return pipeline, data, root / "out", doc, time.perf_counter() - start


def test_rows_the_tables_share_are_one_trained_model(ablation):
    pipeline, _, out, doc, _ = ablation
    rows = doc["rows"]
    full = rows["components"]["+ interaction"]
    assert full == rows["rounds"]["1"] == rows["rollout"]["2s"] == rows["coupling"]["DAWN"]  # K=1, T_w=2
    assert rows["components"]["+ resampler"] == rows["rollout"]["0s"] == rows["rollout"]["0s/w/o Int."]
    assert rows["components"]["+ resampler"] == rows["tokens"]["4"]
    assert rows["components"]["+ predictor"] == rows["rollout"]["2s/w/o Int."]
    tables = trained_tables(load_pipeline(pipeline).model, rounds=(1, 2), horizons=(0, 1, 2), tokens=(4, 8))
    keys = set(unique_variants(tables))
    assert len(keys) == 10 and {p.name for p in (out / "variants").iterdir()} == keys
    t = doc["tables"]
    assert t["components"]["+ interaction"] == t["rounds"]["1"] == t["coupling"]["DAWN"]
    assert t["rollout"]["0s"]["PDMS"] == t["rollout"]["0s"]["w/o Int."] == t["tokens"]["4"]["PDMS"]
    assert t["rollout"]["2s"]["w/o Int."] == t["components"]["+ predictor"]["PDMS"]
    for table in t.values():
        for row in table.values():
            assert 0 <= row["PDMS"] <= 100
    assert set(doc["controls"]) == {"Constant velocity", "Ego-status MLP"}
    text = (out / "ablation.md").read_text()
    for title in ("Components (trained)", "Interactive rounds (trained, R = K)", "World rollout horizon"):
        assert title in text
    assert "| T_w | H_a | PDMS | w/o Int. | Lat. (ms) |" in text and (out / "rounds.png").exists()


def _variant(out: Path, key: str):
    from dawn_model.serialization import read_config

    final = ckpt.resolve_checkpoint(out / "variants" / key)
    return read_config(final / ckpt.MODEL_FILE), ckpt.read_state(final)


def test_each_variant_is_built_and_started_as_defined(ablation):
    _, _, out, doc, _ = ablation
    shared = out / "shared" / "runs"
    expect = {
        "backbone": ("stage1", lambda c: not c.resampler.enabled and c.interaction.train_rounds == 0),
        "proposal": ("stage2", lambda c: c.resampler.enabled and c.interaction.train_rounds == 0),
        "proposal-8tok": ("stage2-8", lambda c: c.resampler.num_latents == 8),
        "predict-then-plan-T2s": ("stage3", lambda c: not c.interaction.interactive),
        "dawn-K2-T2s": ("stage3", lambda c: c.interaction.train_rounds == c.interaction.rounds == 2),
        "dawn-K1-T1s": ("stage3", lambda c: c.interaction.horizon_s == 1.0),
        "dawn-K1-T2s-no-w2a": ("stage3", lambda c: not c.interaction.world_to_action),
        "dawn-K1-T2s-no-a2w": ("stage3", lambda c: not c.interaction.action_to_world),
    }
    for key, (parent, holds) in expect.items():
        cfg, state = _variant(out, key)
        assert holds(cfg), key
        started_from = Path(state["lineage"]["parent"]["path"])
        assert started_from == (shared / parent / "final").resolve(), key
        assert state["step"] == doc["variants"][key]["steps"] > 0
    # the 8-token stage 2 starts from the same stage 1 as the shared 4-token one
    s2 = ckpt.read_state(ckpt.resolve_checkpoint(shared / "stage2-8"))
    assert Path(s2["lineage"]["parent"]["path"]) == (shared / "stage1" / "final").resolve()


def test_a_second_run_trains_and_scores_nothing_again(ablation):
    pipeline, data, out, doc, first = ablation
    mtimes = {p: p.stat().st_mtime for p in out.rglob("model.safetensors")}
    start = time.perf_counter()
    _run(pipeline, data, out)
    again = json.loads((out / "ablation.json").read_text())
    assert again["tables"] == doc["tables"] and again["controls"] == doc["controls"]
    assert {p: p.stat().st_mtime for p in out.rglob("model.safetensors")} == mtimes
    assert time.perf_counter() - start < 0.5 * first


COUPLING = ("dawn-K1-T2s", "dawn-K1-T2s-no-w2a", "dawn-K1-T2s-no-a2w")


@pytest.fixture(scope="module")
def seeded(ablation, tmp_path_factory) -> tuple[Path, dict, dict, dict[Path, float]]:
    """The coupling table with stage-4 seeds 0 and 1, in a copy of the first run's folder (whose seed-0
    runs it reuses): (output folder, its ablation.json, the first run's, mtimes of the copied weights)."""
    pipeline, data, out, doc, _ = ablation
    copy = tmp_path_factory.mktemp("ablate-seeds") / "out"
    shutil.copytree(out, copy)
    mtimes = {p: p.stat().st_mtime for p in (copy / "variants").rglob("model.safetensors")}
    _run(pipeline, data, copy, jobs=2, extra=("--tables", "coupling", "--train-seeds", "0,1"))
    return copy, json.loads((copy / "ablation.json").read_text()), doc, mtimes


def _weights(run: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(ckpt.resolve_checkpoint(run) / ckpt.MODEL_FILE)


def test_each_training_seed_trains_its_own_model_and_seed_0_is_reused(seeded):
    out, doc, _, mtimes = seeded
    assert doc["train_seeds"] == [0, 1]
    for p, t in mtimes.items():
        assert p.stat().st_mtime == t, p  # the pipeline's own seed: the first run's models, untouched
    names = {p.name for p in (out / "variants").iterdir()}
    assert {f"{k}-seed1" for k in COUPLING} <= names and not any(n.endswith("-seed0") for n in names)
    for key in COUPLING:
        seed0, seed1 = _weights(out / "variants" / key), _weights(out / "variants" / f"{key}-seed1")
        assert seed0.keys() == seed1.keys()
        assert any(not (seed0[k] == seed1[k]).all() for k in seed0), key  # another seed, another model
        state = ckpt.read_state(ckpt.resolve_checkpoint(out / "variants" / f"{key}-seed1"))
        shared = out / "shared" / "runs" / "stage3" / "final"
        assert Path(state["lineage"]["parent"]["path"]) == shared.resolve()  # the same stage 3
        assert doc["variants"][f"{key}-seed1"]["train_seed"] == 1


def test_seed_tables_hold_the_mean_and_the_spread_pairs_each_seed(seeded):
    out, doc, first, _ = seeded
    per = doc["tables_by_seed"]
    assert per["0"]["coupling"] == first["tables"]["coupling"]  # seed 0 scores are the first run's
    for label, row in doc["tables"]["coupling"].items():
        for metric, value in row.items():
            expect = (per["0"]["coupling"][label][metric] + per["1"]["coupling"][label][metric]) / 2
            assert value == pytest.approx(expect), (label, metric)
    spread = doc["seed_spread"]
    assert set(spread) == set(COUPLING)
    labels = dict(zip(COUPLING, ("DAWN", "w/o World -> Action", "w/o Action -> World")))
    pdms = {k: [per[s]["coupling"][labels[k]]["PDMS"] for s in ("0", "1")] for k in COUPLING}
    assert "vs_dawn" not in spread["dawn-K1-T2s"]
    for key in COUPLING:
        assert spread[key]["per_seed"] == pytest.approx(pdms[key])
        assert spread[key]["sd"] == pytest.approx(abs(pdms[key][0] - pdms[key][1]) / 2**0.5)
        if key != "dawn-K1-T2s":
            diff = [a - b for a, b in zip(pdms[key], pdms["dawn-K1-T2s"])]
            assert spread[key]["vs_dawn"] == pytest.approx(diff)
    text = (out / "ablation.md").read_text()
    assert "### Training-seed spread" in text
    assert "| variant | seed 0 | seed 1 | mean | sd | vs DAWN |" in text
    assert "once per stage-4 training seed (0, 1)" in text


def test_train_seeds_without_train_is_refused(ablation):
    from dawn_model.cli import app

    _, data, out, _, _ = ablation
    args = ["ablate", "--checkpoint", str(out / "variants" / "proposal"), "--data", str(data)]
    result = CliRunner().invoke(app, [*args, "--train-seeds", "0,1"])
    assert result.exit_code == 2 and "--train-seeds" in result.output


def test_a_pipeline_that_is_not_interactive_is_refused(tmp_path):
    raw = {"model": {"interaction": {"rounds": 0, "train_rounds": 0}}}
    with pytest.raises(ValueError, match="the ablations vary a DAWN pipeline"):
        trained_tables(pipeline_from_dict(raw).model)


@pytest.mark.parametrize(
    ("key", "label"),
    [
        ("predict-then-plan-T2s", "DAWN one rollout then one plan (T_w=2 s)"),
        ("proposal", "DAWN proposal only (K=0)"),
    ],
)
def test_eval_labels_a_variant_by_what_it_was_trained_as(ablation, tmp_path, key, label):
    from dawn_model.cli import app

    _, data, out, _, _ = ablation
    args = ["eval", "--checkpoint", out / "variants" / key, "--data", data, "--protocol", "navsim"]
    args += ["--split", "val", "--mlp-epochs", 5, "--limit", 4, "--out", tmp_path / "r"]
    with one_thread():
        result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    rows = json.loads((tmp_path / "r.json").read_text())["results"]
    assert set(rows) == {label, "Constant velocity", "Ego-status MLP"}


_POOL_PARENT = """
import os, sys, time, multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dawn_model.train.ablation import _quiet_worker

if __name__ == "__main__":
    pool = ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("spawn"), initializer=_quiet_worker, initargs=(1,)
    )
    print(pool.submit(os.getpid).result(), flush=True)
    pool.submit(time.sleep, 600)
    time.sleep(600)
"""


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # an unreaped zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_a_training_worker_exits_when_its_parent_is_killed(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(_POOL_PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    try:
        assert _running(worker)
        parent.send_signal(signal.SIGKILL)  # no cleanup of its pool can run
        parent.wait(10)
        deadline = time.monotonic() + 15.0
        while _running(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _running(worker)
    finally:
        if _running(worker):
            os.kill(worker, signal.SIGKILL)
        parent.stdout.close()
