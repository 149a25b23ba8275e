"""`dawn-model info` and `dawn-model bench`."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dawn_model.cli import app
from dawn_model.serialization import save_model
from tests.fixtures import ROOT
from tests.fixtures.model_support import one_torch_thread, tiny_model

runner = CliRunner()


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _exact(output: str, module: str) -> int:
    row = next(line for line in output.splitlines() if line.startswith(f"| {module} |"))
    return int(row.split("|")[3].strip().replace(",", ""))


def test_info_counts_the_paper_model_on_meta() -> None:
    result = runner.invoke(app, ["info", "--pipeline", str(ROOT / "pipelines" / "paper_navsim.toml")])
    assert result.exit_code == 0, result.output
    out = result.output
    encoder = _exact(out, "encoder")
    assert 300e6 < encoder < 310e6  # ViT-L/16: about 300M
    # predictor: 12 pre-norm blocks of width 384 -> 12 * (4 + 8) * 384^2 weights plus embeddings
    assert 21e6 < _exact(out, "world predictor") < 23e6
    # denoiser: 12 DiT blocks with self-, cross-attention, MLP and a 9 x 384 adaLN projection
    assert 44e6 < _exact(out, "action denoiser") < 48e6
    total = _exact(out, "total (all modules)")
    parts = [
        "encoder",
        "resampler (encoder part)",
        "resampler (decoder, stage 2 only)",
        "conditioning",
        "world predictor",
        "action denoiser",
        "action head",
        "aux planner (stage 2 only)",
    ]
    assert sum(_exact(out, p) for p in parts) == total


def test_info_on_a_bad_pipeline_is_one_line_and_exit_1(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[model.denoiser]\nlayers = 3\n")
    result = runner.invoke(app, ["info", "--pipeline", str(bad)])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and "unknown key 'layers'" in result.output
    assert str(bad) in result.output


TINY_TOML = """
name = "tiny"
[data]
history = 4
future = 6
width = 64
height = 32
poses = 4
[model.encoder]
dim = 32
depth = 1
heads = 2
[model.resampler]
num_latents = 4
dim = 32
heads = 2
encoder_layers = 1
decoder_layers = 1
latent_dim = 24
[model.predictor]
dim = 32
depth = 2
heads = 2
checkpointing = false
[model.denoiser]
dim = 32
depth = 2
heads = 2
modes = 3
[model.interaction]
rounds = 3
horizon_s = 1.5
train_rounds = 2
[model.trajectory]
mean = [2.0, 0.0, 0.0]
std = [2.0, 1.0, 0.2]
"""


def test_bench_prints_every_component_and_round(tmp_path: Path) -> None:
    pipeline = tmp_path / "tiny.toml"
    pipeline.write_text(TINY_TOML)
    weights = tmp_path / "w.safetensors"
    save_model(tiny_model(), weights)  # the same architecture as TINY_TOML
    result = runner.invoke(
        app,
        [
            "bench",
            "--pipeline",
            str(pipeline),
            "--checkpoint",
            str(weights),
            "--repeats",
            "2",
            "--warmup",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    out = result.output
    assert "torch" in out and "threads 1" in out and "cpu" in out
    names = [
        "encoder",
        "resampler",
        "predictor rollout (3 steps, all modes)",
        "denoiser solve (5 steps)",
        "action head",
        "interactive round 1",
        "interactive round 2",
        "interactive round 3",
        "plan end to end (K=3, T_w=1.5 s)",
        "plan end to end (K=0: the proposal)",
    ]
    medians = {}
    for name in names:
        row = next((line for line in out.splitlines() if line.startswith(f"| {name} |")), None)
        assert row is not None, name
        median, low, runs = (cell.strip() for cell in row.split("|")[2:5])
        assert float(median) >= float(low) > 0 and runs == "2"
        medians[name] = float(median)
    assert "interactive round 4" not in out
    # the ratio line is the quotient of the two plan rows (both printed with two decimals)
    ratio = re.search(r"plan at K = 3 / plan at K = 0 = ([0-9.]+)x", out)
    assert ratio is not None, out
    expected = medians["plan end to end (K=3, T_w=1.5 s)"] / medians["plan end to end (K=0: the proposal)"]
    assert float(ratio.group(1)) == pytest.approx(expected, rel=0.02, abs=0.01)
    arithmetic = re.search(
        r"arithmetic: plan at K = 3 / plan at K = 0 = ([0-9.]+)x \(([0-9.]+) / ([0-9.]+) MFLOP", out
    )
    assert arithmetic is not None, out
    flop_ratio, k3, k0 = (float(g) for g in arithmetic.groups())
    assert k3 > k0 > 0 and flop_ratio == pytest.approx(k3 / k0, abs=0.01)
    assert re.search(r"weights .*w\.safetensors", out)


def test_bench_refuses_mismatched_weights(tmp_path: Path) -> None:
    pipeline = tmp_path / "tiny.toml"
    pipeline.write_text(TINY_TOML.replace("modes = 3", "modes = 2"))
    weights = tmp_path / "w.safetensors"
    save_model(tiny_model(), weights)
    result = runner.invoke(app, ["bench", "--pipeline", str(pipeline), "--checkpoint", str(weights)])
    assert result.exit_code == 1 and "do not match the model" in result.output
