"""What a conversion worker imports: a spawned worker pays for every import before its first log, so
the per-log path must not pull in the dataset reader's polars (a third of the start it used to cost)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from dawn_data.synth import get_writer


def test_a_worker_converts_a_log_with_polars_unimportable(tmp_path: Path) -> None:
    src = tmp_path / "navsim"
    get_writer("navsim")(src, logs=1, seconds=3.0, seed=3)
    # The worker's interpreter cannot import polars at all: any use of it on the per-log path fails.
    code = f"""
import sys
sys.modules["polars"] = None
from pathlib import Path
from dawn_data.convert import ConvertOptions, _convert_one
from dawn_data.sources import SOURCES, import_source
src = {str(src)!r}
log = import_source(SOURCES["navsim"])(src).list_logs()[0]
staging = Path({str(tmp_path / "staging")!r})
staging.mkdir()
result = _convert_one(SOURCES["navsim"], src, log, str(staging), ConvertOptions(width=128, height=64))
print(result["status"], result["frames"])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path.cwd())
    assert out.returncode == 0, out.stderr
    status, frames = out.stdout.split()
    assert status == "ok" and int(frames) == 6  # 3 s at 2 Hz


def test_a_worker_of_the_command_line_does_not_load_the_model_package(tmp_path: Path) -> None:
    """A spawned worker re-imports its parent's main module: for `dawn-data` that is the CLI, whose
    cache-latents command comes from the model package's entry point. The parent registers it; its
    workers, which never run a command, must not import it (nor polars through the latent cache)."""
    script = tmp_path / "main.py"
    script.write_text(
        """
import multiprocessing as mp
import sys
from concurrent.futures import ProcessPoolExecutor

from dawn_data.cli import app  # what the dawn-data console script imports


def loaded():
    import sys

    return sorted(m for m in ("polars", "dawn_model", "torch") if m in sys.modules)


if __name__ == "__main__":
    names = [c.name for c in app.registered_commands]
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        print("cache-latents" in names, "dawn_model" in sys.modules, pool.submit(loaded).result())
"""
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=Path.cwd())
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True True []"
