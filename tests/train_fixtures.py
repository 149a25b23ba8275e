"""Session-scoped fixtures of the training tests: one small synthetic corpus, trained stage by stage.

Import the fixtures into a test module (``from tests.train_fixtures import *``). Each stage's run is built
once per session and shared by every module that imports it (pytest would otherwise build a module's
copy of a session fixture again), so that the tests of a later stage do not retrain the earlier ones.
Torch runs single-threaded here: on a shared two-core machine that is several times faster for models
this small than fighting other processes for a second core.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_model_support import one_torch_thread

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "train_tiny.toml"
HISTORY, FUTURE = 4, 4


_BUILT: dict[str, object] = {}


def shared(fn):
    """A session fixture built once per test session, however many test modules import it."""

    @functools.wraps(fn)
    def once(*args, **kwargs):
        if fn.__name__ not in _BUILT:
            with one_thread():
                _BUILT[fn.__name__] = fn(*args, **kwargs)
        return _BUILT[fn.__name__]

    return pytest.fixture(scope="session")(once)


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env.pop("RANK", None)
    env.pop("WORLD_SIZE", None)
    return env


def run_module(module: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m module args...`` in a fresh process; raises with its output if it fails."""
    proc = subprocess.run(
        [sys.executable, "-m", module, *map(str, args)],
        env=subprocess_env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"{module} {' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
        )
    return proc


def tiny_pipeline_text(**stage_overrides: dict[str, object]) -> str:
    """The tiny pipeline TOML with some [stageN] keys replaced, e.g. stage3={"batch_size": 16}."""
    lines = TINY.read_text(encoding="utf-8").splitlines()
    section = None
    out = []
    for line in lines:
        if line.startswith("["):
            section = line.strip("[] ")
        key = line.split("=")[0].strip() if "=" in line else None
        over = stage_overrides.get(section or "", {})
        if key in over:
            value = over[key]
            line = f"{key} = {value!r}" if not isinstance(value, str) else f'{key} = "{value}"'
        out.append(line)
    return "\n".join(out) + "\n"


one_thread = one_torch_thread


@pytest.fixture(autouse=True)
def single_thread():
    """Every test of a module that imports these fixtures runs torch on one thread (restored after)."""
    with one_thread():
        yield


@shared
def synth_dataset(tmp_path_factory) -> Path:
    """2 synthetic nuScenes logs x 20 s at 64x32 (80 frames), indexed with history 4 and future 4."""
    from dawn_data.convert import ConvertOptions, convert
    from dawn_data.dataset import Dataset
    from dawn_data.synth import get_writer
    from dawn_data.windows import build_index

    root = tmp_path_factory.mktemp("synth")
    get_writer("nuscenes")(root / "src", logs=2, seconds=20.0, seed=3)
    convert("nuscenes", root / "src", root / "ds", options=ConvertOptions(width=64, height=32))
    build_index(Dataset(root / "ds"), HISTORY, FUTURE, 1)
    return root / "ds"


def train_stage(stage: int, out: Path, **kwargs) -> Path:
    """Train a stage of the tiny pipeline in this process on every split; returns the run folder."""
    from dawn_model.train.cli import run_stage

    run_stage(
        stage,
        kwargs.pop("pipeline", TINY),
        out=out,
        workers=kwargs.pop("workers", 0),
        split=kwargs.pop("split", "all"),
        **kwargs,
    )
    return out


@shared
def stage1_run(tmp_path_factory, synth_dataset) -> Path:
    return train_stage(1, tmp_path_factory.mktemp("runs") / "stage1", data=synth_dataset)


@shared
def encoder_cache(tmp_path_factory, synth_dataset, stage1_run) -> Path:
    from dawn_model.train.cache_latents import build_cache

    out = tmp_path_factory.mktemp("caches") / "encoder"
    build_cache(synth_dataset, stage1_run, "encoder", out, dtype="fp32", shard_size=24, progress=False)
    return out


@shared
def stage2_run(tmp_path_factory, encoder_cache) -> Path:
    return train_stage(2, tmp_path_factory.mktemp("runs") / "stage2", cache=encoder_cache)


@shared
def resampler_cache(tmp_path_factory, synth_dataset, stage2_run) -> Path:
    from dawn_model.train.cache_latents import build_cache

    out = tmp_path_factory.mktemp("caches") / "resampler"
    build_cache(synth_dataset, stage2_run, "resampler", out, dtype="bf16", shard_size=24, progress=False)
    return out


@shared
def stage3_run(tmp_path_factory, resampler_cache) -> Path:
    return train_stage(3, tmp_path_factory.mktemp("runs") / "stage3", cache=resampler_cache)


@shared
def stage4_run(tmp_path_factory, resampler_cache, stage3_run) -> Path:
    return train_stage(4, tmp_path_factory.mktemp("runs") / "stage4", cache=resampler_cache, init=stage3_run)


def losses(run: Path, key: str = "loss") -> list[float]:
    from dawn_model.train.logging import read_metrics

    return [r[key] for r in read_metrics(run)]


def first_last_ratio(run: Path, key: str = "loss") -> float:
    """Mean of the last 10 % of a run's per-step values over the mean of the first 10 %."""
    import numpy as np

    values = np.asarray(losses(run, key))
    k = max(1, len(values) // 10)
    return float(values[-k:].mean() / values[:k].mean())
