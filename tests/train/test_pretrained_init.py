"""Training from pretrained V-JEPA 2 weights (``--init-encoder``): a Hugging Face ``VJEPA2Model`` folder, an
official ``.pt`` with ``encoder`` and ``target_encoder``, or a Hub id; stage 1 and, when stage 1 is skipped,
the encoder-level cache and stage 2 from it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from dawn_data.errors import DawnDataError
from dawn_model.config import load_pipeline
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.distributed import DistEnv
from tests.fixtures.training import ROOT, one_thread, subprocess_env, tiny_pipeline_text

SIZE = 32  # square clips: the reference implementation positions RoPE on a square grid only


@pytest.fixture(autouse=True)
def _one_thread():
    with one_thread():
        yield


@pytest.fixture(scope="module")
def square(tmp_path_factory) -> tuple[Path, Path]:
    """(dataset at 32x32, tiny pipeline at 32x32 whose encoder is the saved model's architecture)."""
    from dawn_data.convert import ConvertOptions, convert
    from dawn_data.dataset import Dataset
    from dawn_data.synth import get_writer
    from dawn_data.windows import build_index

    root = tmp_path_factory.mktemp("square")
    get_writer("nuscenes")(root / "src", logs=2, seconds=8.0, seed=5)
    convert("nuscenes", root / "src", root / "ds", options=ConvertOptions(width=SIZE, height=SIZE))
    build_index(Dataset(root / "ds"), 4, 4, 1)
    short = {"epochs": 1, "warmup_epochs": 0, "batch_size": 4}
    text = tiny_pipeline_text(stage1=short, stage2=short)
    text = text.replace("width = 64\n", f"width = {SIZE}\n").replace("height = 32\n", f"height = {SIZE}\n")
    (root / "square.toml").write_text(text, encoding="utf-8")
    return root / "ds", root / "square.toml"


def _hf_model(directory: Path, seed: int = 0):
    """A small VJEPA2Model with the tiny pipeline's encoder architecture, saved by transformers."""
    from transformers import VJEPA2Config, VJEPA2Model

    config = VJEPA2Config(
        crop_size=SIZE, frames_per_clip=4, patch_size=8, tubelet_size=2, hidden_size=32, num_hidden_layers=2,
        num_attention_heads=2, mlp_ratio=2.0, pred_hidden_size=32, pred_num_attention_heads=2,
        pred_num_hidden_layers=1, pred_num_mask_tokens=2,
    )  # fmt: skip
    torch.manual_seed(seed)
    hf = VJEPA2Model(config).eval()
    with torch.no_grad():  # away from the initialisation, so that a missed weight shows
        for p in hf.parameters():
            p.normal_(0.0, 0.05).add_(1.0 if p.ndim == 1 and p.shape[0] == 32 else 0.0)
    hf.save_pretrained(directory)
    return hf


def _reference_targets(hf, video: torch.Tensor, targets: list[torch.Tensor]) -> list[torch.Tensor]:
    """What stage 1's teacher targets must be: VJEPA2Model's features, layer-normed, at the targets."""
    with torch.no_grad():
        h = hf(pixel_values_videos=video.transpose(1, 2), skip_predictor=True).last_hidden_state
        h = F.layer_norm(h, (h.shape[-1],))
    return [torch.gather(h, 1, t.unsqueeze(-1).expand(-1, -1, h.shape[-1])) for t in targets]


def _first_step(task) -> dict:
    """The forward inputs of step 0 (masks, the teacher's targets) for the first four windows."""
    batch = task.collate([task.dataset[i] for i in range(4)])
    return task.inputs(batch, 0, DistEnv(), 0)


def test_stage1_from_a_hugging_face_folder(tmp_path, square):
    from dawn_model.train.stage1 import Stage1Task

    data, pipeline = square
    hf = _hf_model(tmp_path / "hf")
    task = Stage1Task(load_pipeline(pipeline), data, init_encoder=tmp_path / "hf", split="all", num_workers=0)
    inputs = _first_step(task)
    expected = _reference_targets(hf, inputs["video"], inputs["targets"])
    for ours, ref in zip(inputs["teacher_features"], expected):
        assert ours.shape == ref.shape and (ours - ref).abs().max() < 1e-5
    # the student starts from the same weights as the teacher
    for (name, a), (_, b) in zip(task.model.encoder.state_dict().items(), task.teacher.state_dict().items()):
        assert torch.equal(a, b), name
    assert task.describe()["pretrained"]["kind"] == "huggingface"


def test_stage1_from_an_official_checkpoint_and_training_continues(tmp_path, square):
    from dawn_model.train.cli import run_stage
    from dawn_model.train.logging import read_metrics
    from dawn_model.train.stage1 import Stage1Task
    from dawn_model.weights import hf_to_encoder_state_dict, read_hf_state_dict

    data, pipeline = square
    hf = _hf_model(tmp_path / "hf")
    teacher = hf_to_encoder_state_dict(read_hf_state_dict(tmp_path / "hf"), tmp_path / "hf")
    student = {k: v + 0.01 * torch.randn_like(v) for k, v in teacher.items()}  # a student ahead of its EMA
    pt = tmp_path / "vjepa2.pt"
    torch.save(
        {
            "encoder": {f"module.backbone.{k}": v for k, v in student.items()},
            "target_encoder": {f"module.backbone.{k}": v for k, v in teacher.items()},
            "epoch": 3,
        },
        pt,
    )
    task = Stage1Task(load_pipeline(pipeline), data, init_encoder=pt, split="all", num_workers=0)
    assert all(torch.equal(task.model.encoder.state_dict()[k], v) for k, v in student.items())
    inputs = _first_step(task)
    expected = _reference_targets(hf, inputs["video"], inputs["targets"])
    for ours, ref in zip(inputs["teacher_features"], expected):
        assert (ours - ref).abs().max() < 1e-5  # the teacher is the target_encoder

    run = run_stage(
        1, pipeline, data=data, out=tmp_path / "run", init_encoder=str(pt), workers=0, split="all"
    )
    assert run is not None and "stage 1:" in run
    losses = [r["loss"] for r in read_metrics(tmp_path / "run")]
    assert len(losses) >= 3 and all(torch.isfinite(torch.tensor(losses)))
    final = ckpt.resolve_checkpoint(tmp_path / "run")
    weights = ckpt.read_tensors(final, ckpt.MODEL_FILE)
    key = "blocks.0.attn.qkv.weight"
    assert not torch.equal(weights[f"encoder.{key}"], student[key])  # trained on from the pretrained start
    assert (weights[f"encoder.{key}"] - student[key]).abs().max() < 0.5
    assert ckpt.read_state(final)["lineage"]["pretrained"]["entries"] == ["encoder", "target_encoder"]


def test_stage1_refuses_weights_of_another_architecture(tmp_path, square):
    from dawn_model.train.stage1 import Stage1Task

    data, pipeline = square
    _hf_model(tmp_path / "hf")
    wide = tmp_path / "wide.toml"
    wide.write_text(
        pipeline.read_text().replace("dim = 32\ndepth = 2\nheads = 2", "dim = 48\ndepth = 2\nheads = 2", 1)
    )
    with pytest.raises(
        DawnDataError, match=r"do not fit the pipeline's \[model.encoder\]: dim 32 \(pipeline: 48\)"
    ):
        Stage1Task(load_pipeline(wide), data, init_encoder=tmp_path / "hf", split="all", num_workers=0)
    with pytest.raises(DawnDataError, match="not both"):
        Stage1Task(load_pipeline(pipeline), data, init=tmp_path, init_encoder=tmp_path / "hf", split="all")


def test_encoder_cache_and_stage2_from_pretrained_weights_when_stage1_is_skipped(tmp_path, square):
    from dawn_data.dataset import Dataset
    from dawn_data.latent_cache import LatentCache
    from dawn_model.train.cache_latents import build_cache
    from dawn_model.train.cli import run_stage
    from dawn_model.train.video_data import clip_tensor

    data, pipeline = square
    hf = _hf_model(tmp_path / "hf")
    cache = tmp_path / "cache"

    def from_weights() -> str | None:
        kw = {"init_encoder": tmp_path / "hf", "pipeline": pipeline, "dtype": "fp32", "progress": False}
        return build_cache(data, None, "encoder", cache, **kw)

    from_weights()
    c = LatentCache(cache)
    parent = ckpt.resolve_checkpoint(cache / "checkpoint")
    assert ckpt.read_state(parent)["stage"] == 0 and c.checkpoint_sha256 == ckpt.checkpoint_sha256(parent)
    w = c.index.row(3, named=True)
    ds = Dataset(data)
    frames = ds.read_video(w["log_id"], list(range(w["anchor_frame"] - 3, w["anchor_frame"] + 1)))
    with torch.no_grad():
        ref = hf(pixel_values_videos=clip_tensor(torch.from_numpy(frames)[None]).transpose(1, 2),
                 skip_predictor=True).last_hidden_state[0]  # fmt: skip
    assert (torch.from_numpy(c.read("dense", [3])[0]) - ref).abs().max() < 1e-5
    # built again from the same weights: the same checkpoint identity, every shard kept
    again = from_weights()
    assert "already done" in again
    # stage 2 starts from the stage-0 checkpoint the cache names, and carries its teacher encoder on
    run_stage(2, pipeline, cache=cache, out=tmp_path / "s2", workers=0, split="all", max_steps=2)
    s2 = ckpt.resolve_checkpoint(tmp_path / "s2")
    t0, t2 = ckpt.read_tensors(parent, ckpt.TEACHER_FILE), ckpt.read_tensors(s2, ckpt.TEACHER_FILE)
    assert all(torch.equal(t0[k], t2[k]) for k in t0 if k.startswith("encoder."))
    with pytest.raises(DawnDataError, match="encoder-level caches"):
        build_cache(data, None, "resampler", tmp_path / "c2", init_encoder=tmp_path / "hf", pipeline=pipeline)


def test_a_hub_id_without_network_is_one_line(tmp_path, square):
    data, pipeline = square
    env = {**subprocess_env(), "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf-home")}
    args = ["--stage", "1", "--pipeline", pipeline, "--data", data, "--out", tmp_path / "run"]
    proc = subprocess.run(
        [sys.executable, "-m", "dawn_model.train", "train", *map(str, args)]
        + ["--init-encoder", "nobody-here/vjepa2-none"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: nobody-here/vjepa2-none: is not a local path")
    assert "Hugging Face Hub could not provide it" in lines[0]
    assert not (tmp_path / "run").exists()
