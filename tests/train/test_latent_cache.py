"""Latent cache: format, resumable and distributed writing, refusal of foreign caches, and cached latents
equal to latents recomputed from the videos."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.latent_cache import (
    CachePlan,
    LatentCache,
    finalize,
    from_bf16_bits,
    open_for_writing,
    read_safetensors_header,
    shard_path,
    to_bf16_bits,
    write_shard,
)
from tests.fixtures.training import ROOT, TINY, subprocess_env


# format ------------------------------------------------------------------------------------------------
def test_bf16_bits_match_torch_rounding():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [rng.normal(0, 3, 5000), rng.normal(0, 1e-30, 100), [0.0, -0.0, np.inf, -np.inf, 3.4e38]]
    )
    x = x.astype(np.float32)
    bits = to_bf16_bits(x)
    expect = torch.from_numpy(x).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    assert np.array_equal(bits, expect)
    assert np.array_equal(from_bf16_bits(bits), torch.from_numpy(x).to(torch.bfloat16).float().numpy())
    assert np.isnan(from_bf16_bits(to_bf16_bits(np.array([np.nan], np.float32))))[0]


def _plan(n: int = 10, dtype: str = "bf16", shard_size: int = 4, sha: str = "a" * 64, fp: str = "f" * 64):
    windows = pl.DataFrame(
        {
            "window_id": [f"log-{i // 6}/{i % 6:05d}" for i in range(n)],
            "log_id": [f"log-{i // 6}" for i in range(n)],
            "anchor_frame": [i % 6 for i in range(n)],
            "split": ["train" if i % 3 else "val" for i in range(n)],
        }
    )
    return CachePlan(
        level="resampler",
        dataset_path="/data/x",
        dataset_fingerprint=fp,
        windows_name="windows-h4-f4-s1.parquet",
        windows=windows,
        shapes={"z": (2, 3), "z_target": (4, 2, 3)},
        dtype=dtype,
        shard_size=shard_size,
        checkpoint={"path": "/ckpt", "sha256": sha},
    )


def _arrays(plan: CachePlan, shard: int) -> dict[str, np.ndarray]:
    start, stop = plan.shard_rows(shard)
    rows = np.arange(start, stop, dtype=np.float32)
    return {
        name: rows.reshape(-1, *[1] * len(s))
        + np.linspace(-1, 1, int(np.prod(s)), dtype=np.float32).reshape(s)
        for name, s in plan.shapes.items()
    }


def _write_all(cache, plan, shards=None):
    for s in open_for_writing(cache, plan) if shards is None else shards:
        write_shard(cache, plan, s, _arrays(plan, s))
    finalize(cache, plan)


@pytest.mark.parametrize("dtype", ["bf16", "fp16", "fp32"])
def test_round_trip_through_memory_mapped_shards(tmp_path, dtype):
    from safetensors.torch import load_file

    plan = _plan(dtype=dtype)
    _write_all(tmp_path / "c", plan)
    cache = LatentCache(tmp_path / "c")
    assert len(cache) == 10 and plan.num_shards == 3
    assert cache.index["shard"].to_list() == [0] * 4 + [1] * 4 + [2] * 2
    assert cache.index["row"].to_list() == [0, 1, 2, 3] * 2 + [0, 1]
    assert cache.index["split"].to_list() == plan.windows["split"].to_list()
    tol = {"bf16": 1e-2, "fp16": 1e-3, "fp32": 0}[dtype]
    pos = [9, 0, 5, 4]
    got = cache.read("z_target", pos)
    expect = np.concatenate([_arrays(plan, p // 4)["z_target"][[p % 4]] for p in pos])
    assert got.shape == (4, 4, 2, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, expect, rtol=tol, atol=tol)
    assert np.array_equal(cache.positions_of(["log-1/00003", "log-0/00000"]), [9, 0])
    # the shards are ordinary safetensors files
    official = load_file(str(shard_path(tmp_path / "c", 1)))
    np.testing.assert_allclose(official["z"].float().numpy(), cache.read("z", [4, 5, 6, 7]), rtol=0, atol=0)
    header, _ = read_safetensors_header(shard_path(tmp_path / "c", 1))
    assert header["__metadata__"]["plan_fingerprint"] == plan.fingerprint
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["complete"] and manifest["checkpoint"]["sha256"] == "a" * 64
    assert manifest["dataset"]["fingerprint"] == "f" * 64 and manifest["shapes"]["z"] == [2, 3]


def test_resume_skips_finished_shards_and_rewrites_partial_ones(tmp_path):
    cache = tmp_path / "c"
    plan = _plan()
    assert open_for_writing(cache, plan) == [0, 1, 2]
    write_shard(cache, plan, 0, _arrays(plan, 0))
    write_shard(cache, plan, 1, _arrays(plan, 1))
    # a killed run: shard 1 truncated mid-file, shard 2 only a temporary file
    data = shard_path(cache, 1).read_bytes()
    shard_path(cache, 1).write_bytes(data[: len(data) - 7])
    tmp2 = shard_path(cache, 2).with_name(".shard-00002.safetensors.tmp")
    tmp2.write_bytes(b"partial")
    with pytest.raises(DawnDataError, match="incomplete"):
        LatentCache(cache)  # the manifest says so until finalize
    before = shard_path(cache, 0).stat().st_mtime_ns
    pending = open_for_writing(cache, plan)
    assert pending == [1, 2] and not tmp2.exists()
    _write_all(cache, plan, pending)
    assert shard_path(cache, 0).stat().st_mtime_ns == before
    np.testing.assert_allclose(LatentCache(cache).read("z", [5]), _arrays(plan, 1)["z"][[1]], rtol=1e-2)
    assert open_for_writing(cache, plan) == []  # nothing left to do


def test_distributed_ranks_write_disjoint_shards_and_the_same_index(tmp_path):
    plan = _plan(n=11, shard_size=2)
    single, multi = tmp_path / "single", tmp_path / "multi"
    _write_all(single, plan)
    mine = [open_for_writing(multi, plan, rank, 3) for rank in range(3)]
    assert sorted(sum(mine, [])) == list(range(plan.num_shards)) and mine[1] == [1, 4]
    for rank_shards in mine:
        for s in rank_shards:
            write_shard(multi, plan, s, _arrays(plan, s))
    finalize(multi, plan)
    assert (single / "index.parquet").read_bytes() == (multi / "index.parquet").read_bytes()
    for s in range(plan.num_shards):
        assert shard_path(single, s).read_bytes() == shard_path(multi, s).read_bytes()


def test_a_cache_of_other_inputs_is_refused(tmp_path):
    cache = tmp_path / "c"
    _write_all(cache, _plan())
    with pytest.raises(DawnDataError, match="checkpoint sha256 aaaaaaaaaaaa vs bbbbbbbbbbbb"):
        open_for_writing(cache, _plan(sha="b" * 64))
    with pytest.raises(DawnDataError, match="dataset fingerprint"):
        open_for_writing(cache, _plan(fp="e" * 64))
    with pytest.raises(DawnDataError, match="dtype 'bf16' vs 'fp32'"):
        open_for_writing(cache, _plan(dtype="fp32"))
    # with overwrite every stale shard is rewritten under the new plan
    other = _plan(sha="b" * 64)
    assert open_for_writing(cache, other, overwrite=True) == [0, 1, 2]
    with pytest.raises(DawnDataError, match="not a latent cache"):
        LatentCache(tmp_path)
    with pytest.raises(DawnDataError, match="exists and is not a latent cache"):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "x.txt").write_text("x")
        open_for_writing(tmp_path / "other", _plan())


def test_dawn_data_cache_modules_do_not_import_torch():
    code = (
        "import sys, dawn_data.latent_cache, dawn_data.cache_cli, dawn_data.cli; "
        "print('torch' in sys.modules, 'dawn_model.dawn' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=subprocess_env(), capture_output=True, text=True
    )
    assert out.stdout.strip() == "False False", out.stderr


def test_dawn_data_imports_nothing_from_dawn_model():
    """The dependency runs one way: no module of dawn_data imports or names the model package; the
    cache-latents command reaches dawn-data through the dawn_data.commands entry point."""
    import ast

    offenders = []
    for path in sorted((ROOT / "dawn_data").rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        for node in ast.walk(ast.parse(text)):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            offenders += [f"{path.name}: import {n}" for n in names if n.split(".")[0] == "dawn_model"]
        if "dawn_model" in text:
            offenders.append(f"{path.name}: names dawn_model")
    assert offenders == []
    from dawn_data.cache_cli import cache_latents

    assert cache_latents.__module__ == "dawn_model.train.cache_latents"  # provided by the entry point
    proc = subprocess.run(
        [str(Path(sys.executable).parent / "dawn-data"), "cache-latents", "--help"],
        cwd=ROOT,
        env=subprocess_env(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0 and "--init-encoder" in proc.stdout and "--level" in proc.stdout


# real latents ------------------------------------------------------------------------------------------
def _load(run):
    from dawn_model.serialization import load_model
    from dawn_model.train import checkpoint as ckpt

    d = ckpt.resolve_checkpoint(run)
    model = load_model(d / ckpt.MODEL_FILE).eval()
    teacher = ckpt.read_tensors(d, ckpt.TEACHER_FILE)
    return model, teacher, ckpt.checkpoint_sha256(d)


def _window_video(ds: Dataset, window: dict, last: int):
    from dawn_model.train.video_data import clip_tensor

    frames = ds.read_video(window["log_id"], list(range(window["first_frame"], last + 1)))
    return clip_tensor(torch.from_numpy(frames)[None])  # (1, 3, T, H, W)


def test_cached_encoder_tokens_equal_recomputed_ones(synth_dataset, stage1_run, encoder_cache):
    cache = LatentCache(encoder_cache)
    model, _, sha = _load(stage1_run)
    cache.check(level="encoder", dataset=Dataset(synth_dataset), checkpoint_sha256=sha)
    ds = Dataset(synth_dataset)
    windows = ds.windows(4, 4, 1)
    assert cache.index["window_id"].to_list() == windows["window_id"].to_list()
    assert cache.manifest["num_shards"] == 3 and cache.shapes == {"dense": (64, 32)}
    for pos in (0, 30, len(windows) - 1):  # first, middle shard, last window of the other log
        w = windows.row(pos, named=True)
        with torch.no_grad():
            dense = model.encoder(_window_video(ds, w, w["anchor_frame"]))[0].numpy()
        np.testing.assert_allclose(cache.read("dense", [pos])[0], dense, rtol=1e-4, atol=1e-4)
    # and they are not all alike: different windows give different tokens
    assert np.abs(cache.read("dense", [0]) - cache.read("dense", [30])).mean() > 1e-2


def test_cached_resampler_latents_equal_recomputed_ones(synth_dataset, stage2_run, resampler_cache):
    from dawn_model.dawn import encode_clip

    cache = LatentCache(resampler_cache)
    model, teacher, sha = _load(stage2_run)
    assert cache.checkpoint_sha256 == sha and cache.dtype == "bf16"
    assert cache.shapes == {"z": (4, 16), "z_target": (4, 4, 16)}
    t_enc, t_res = copy.deepcopy(model.encoder), copy.deepcopy(model.resampler)
    t_enc.load_state_dict({k[8:]: v for k, v in teacher.items() if k.startswith("encoder.")})
    t_res.load_state_dict({k[10:]: v for k, v in teacher.items() if k.startswith("resampler.")})
    # the teacher has moved away from the student by EMA, so z and z_target really come from two models
    assert any(
        not torch.equal(a, b)
        for a, b in zip(t_res.state_dict().values(), model.resampler.state_dict().values())
    )
    ds = Dataset(synth_dataset)
    windows = ds.windows(4, 4, 1)
    for pos in (3, 40):
        w = windows.row(pos, named=True)
        video = _window_video(ds, w, w["last_frame"])  # history + future frames
        with torch.no_grad():
            z = model.encode(video[:, :, :4])[0].numpy()
            z_target = torch.cat(
                [encode_clip(t_enc, t_res, video[:, :, f + 1 : f + 5]) for f in range(4)]
            ).numpy()
        scale = np.abs(z_target).max()
        np.testing.assert_allclose(cache.read("z", [pos])[0], z, atol=1e-2 * np.abs(z).max())
        np.testing.assert_allclose(cache.read("z_target", [pos])[0], z_target, atol=1e-2 * scale)


def test_training_refuses_a_cache_of_another_dataset_or_checkpoint(
    tmp_path, synth_dataset, stage1_run, stage2_run, encoder_cache, resampler_cache
):
    import shutil

    from dawn_data.windows import build_index
    from dawn_model.config import load_pipeline
    from dawn_model.train.stage2 import Stage2Task
    from dawn_model.train.stage3 import Stage3Task

    pipeline = load_pipeline(TINY)
    # the same corpus, but its metadata no longer agrees: another fingerprint
    other = tmp_path / "other"
    shutil.copytree(synth_dataset, other)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["num_frames"] -= 1
    (other / "meta" / "info.json").write_text(json.dumps(info))
    build_index(Dataset(other), 4, 4, 1)
    with pytest.raises(DawnDataError, match="was built from another dataset"):
        Stage3Task(pipeline, data=other, cache=resampler_cache, split="all")
    with pytest.raises(DawnDataError, match="is not the checkpoint the cache"):
        Stage3Task(pipeline, cache=resampler_cache, init=stage1_run, split="all")
    with pytest.raises(DawnDataError, match="holds encoder-level latents"):
        Stage3Task(pipeline, cache=encoder_cache, split="all")
    # a cache whose checkpoint file changed since it was built
    moved = tmp_path / "cache"
    shutil.copytree(encoder_cache, moved)
    manifest = json.loads((moved / "manifest.json").read_text())
    manifest["checkpoint"]["sha256"] = "0" * 64
    (moved / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DawnDataError, match="is not the checkpoint the cache"):
        Stage2Task(pipeline, cache=moved, split="all")


def test_cache_command_refuses_foreign_folder_with_one_line(
    tmp_path, synth_dataset, stage1_run, encoder_cache
):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dawn_model.train.cache_latents",
            str(synth_dataset),
            "--checkpoint",
            str(stage1_run),
            "--level",
            "encoder",
            "--out",
            str(encoder_cache),
            "--dtype",
            "bf16",
        ],
        cwd=ROOT,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "holds a latent cache of different inputs" in lines[0] and "dtype" in lines[0]


def test_torchrun_cache_equals_single_process_cache(tmp_path, synth_dataset, stage1_run, encoder_cache):
    out = tmp_path / "c2"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "dawn_model.train.cache_latents",
            str(synth_dataset),
            "--checkpoint",
            str(stage1_run),
            "--level",
            "encoder",
            "--out",
            str(out),
            "--dtype",
            "fp32",
            "--shard-size",
            "24",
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
    assert (out / "index.parquet").read_bytes() == (encoder_cache / "index.parquet").read_bytes()
    for s in range(3):  # each rank wrote its shards with the bytes a single process writes
        assert shard_path(out, s).read_bytes() == shard_path(encoder_cache, s).read_bytes()
    assert (
        json.loads((out / "manifest.json").read_text())["plan_fingerprint"]
        == LatentCache(encoder_cache).manifest["plan_fingerprint"]
    )
