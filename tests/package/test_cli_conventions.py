"""Command-line conventions shared by `dawn-data` and `dawn-model`: --version, choices whose unknown
values are usage errors (exit 2), `info --json`, progress bars on stderr."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

import dawn_data
from dawn_data.cli import app as data_app
from dawn_data.info import describe
from dawn_model.cli import app as model_app

runner = CliRunner()


@pytest.fixture()
def dataset(small_navsim, tmp_path):
    """A copy of the shared small dataset without its index (the index test writes it)."""
    copy = tmp_path / "data"
    shutil.copytree(small_navsim, copy, ignore=shutil.ignore_patterns("index"))
    return copy


@pytest.mark.parametrize(("app", "prog"), [(data_app, "dawn-data"), (model_app, "dawn-model")])
def test_version(app, prog):
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"{prog} {dawn_data.__version__}"


UNKNOWN_CHOICES = [
    (data_app, ["synth", "kitti", "--out", "x"]),
    (data_app, ["convert", "kitti", "--src", "x", "--out", "y"]),
    (data_app, ["convert", "navsim", "--src", "x", "--out", "y", "--split", "holdout"]),
    (data_app, ["cache-latents", "d", "--checkpoint", "c", "--out", "o", "--level", "pixels"]),
    (
        data_app,
        ["cache-latents", "d", "--checkpoint", "c", "--out", "o", "--level", "encoder", "--dtype", "int4"],
    ),
    (
        data_app,
        [
            "cache-latents",
            "d",
            "--checkpoint",
            "c",
            "--out",
            "o",
            "--level",
            "encoder",
            "--precision",
            "tf32",
        ],
    ),
    (model_app, ["bench", "--pipeline", "demo", "--device", "tpu"]),
    (model_app, ["bench", "--pipeline", "demo", "--dtype", "int8"]),
    (model_app, ["eval", "--checkpoint", "c", "--data", "d", "--protocol", "carla"]),
    (
        model_app,
        ["eval", "--checkpoint", "c", "--data", "d", "--protocol", "navsim", "--ablate", "everything"],
    ),
    (model_app, ["eval", "--checkpoint", "c", "--data", "d", "--protocol", "navsim", "--device", "abacus"]),
    (model_app, ["eval", "--checkpoint", "c", "--data", "d", "--protocol", "navsim", "--split", "holdout"]),
    (model_app, ["ablate", "--checkpoint", "c", "--data", "d", "--protocol", "carla"]),
    (model_app, ["visualize", "--checkpoint", "c", "--data", "d", "--out", "o", "--protocol", "carla"]),
    (model_app, ["navsim-submission", "--checkpoint", "c", "--data", "d", "--out", "o.pkl", "--split", "x"]),
]


@pytest.mark.parametrize(
    ("app", "args"), UNKNOWN_CHOICES, ids=[" ".join(a[:1] + a[-1:]) for _, a in UNKNOWN_CHOICES]
)
def test_unknown_choice_is_a_usage_error(app, args):
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output


def test_help_lists_the_choices():
    result = runner.invoke(data_app, ["convert", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for source in ("nuscenes", "navsim", "covla", "drivingdojo", "mcap"):
        assert source in result.stdout


def test_data_info_json_matches_the_text(dataset):
    result = runner.invoke(data_app, ["info", str(dataset), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["logs"] == 4 and doc["frames"] == 96 and doc["image_size"] == [128, 64]
    assert doc["splits"] == {"test": {"logs": 1, "frames": 24}, "train": {"logs": 3, "frames": 72}}
    assert doc["disk_bytes"]["total"] >= doc["disk_bytes"]["videos"] > 0
    assert "logs         4, frames 96" in describe(dataset)


def test_model_info_json():
    result = runner.invoke(model_app, ["info", "--pipeline", "paper_navsim", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    counts = {m["name"]: m["parameters"] for m in doc["modules"]}
    assert doc["pipeline"] == "paper_navsim"
    assert counts["total at inference"] == 442_836_740  # the README's table
    assert counts["encoder"] == 303_885_312


@pytest.mark.parametrize("command", ["index", "validate", "merge"])
def test_progress_bar_on_stderr(dataset, tmp_path, command):
    if command == "index":
        args = ["index", str(dataset), "--history", "4", "--future", "12"]
    elif command == "validate":
        args = ["validate", str(dataset)]
    else:
        args = ["merge", str(dataset), "--out", str(tmp_path / "merged")]
    result = runner.invoke(data_app, args)
    assert result.exit_code == 0, result.output
    assert f"{command}: 100%" in result.stderr and "4/4" in result.stderr
    assert "100%" not in result.stdout  # results only on stdout
