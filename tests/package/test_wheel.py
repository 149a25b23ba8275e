"""The built wheel is the checkout: installed into a fresh environment outside the source tree, it
converts a corpus and finds its shipped pipelines, reading the same schema files as the checkout.

The fresh environment reuses this environment's installed dependencies (a `.pth` file naming its
site-packages, and `--no-deps`), so the test needs no network and no second download of torch; only
the package itself comes from the wheel.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("setuptools", reason="building the wheel offline needs setuptools (the dev extra)")

# what the build reads: the packages, the shipped folders and the files pyproject.toml names
BUILD_INPUTS = ("pyproject.toml", "setup.py", "README.md", "dawn_data", "dawn_model", "schemas", "pipelines")


def repo_root() -> Path:
    here = Path(__file__).resolve().parent
    while not (here / "pyproject.toml").exists():
        if here.parent == here:
            raise RuntimeError("no pyproject.toml above the tests")
        here = here.parent
    return here


def run(cmd: list[str], cwd: Path, env: dict[str, str]) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """(bin folder of a fresh environment holding only the wheel, the environment to run it in)."""
    root = repo_root()
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in BUILD_INPUTS:
        path = root / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "DAWN_SCHEMAS")}
    env["PIP_NO_INDEX"] = "1"
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    pip = [sys.executable, "-m", "pip"]
    run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp / "dist"), str(src)],
        tmp,
        env,
    )
    wheels = list((tmp / "dist").glob("dawn_toolkit-*.whl"))
    assert len(wheels) == 1, wheels

    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp, env)
    python = venv / "bin" / "python"
    purelib = run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp, env)
    # this environment's dependencies, after the fresh environment's own site-packages
    (Path(purelib.strip()) / "reuse-test-env.pth").write_text(
        "\n".join(site.getsitepackages()) + "\n", encoding="utf-8"
    )
    run([*pip, "--python", str(python), "install", "--no-deps", "-q", str(wheels[0])], tmp, env)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return venv / "bin", env


def test_wheel_ships_the_checkout_schemas_and_pipelines(installed, tmp_path):
    bin_dir, env = installed
    root = repo_root()
    out = run(
        [
            str(bin_dir / "python"),
            "-c",
            "import dawn_data, dawn_model\n"
            "from dawn_data.schema import schemas_dir\n"
            "from dawn_model.pipeline_files import pipelines_dir\n"
            "import dawn_model.navsim_config as navsim_config\n"
            "print(dawn_data.__file__); print(schemas_dir()); print(pipelines_dir())\n"
            "print(navsim_config.__file__)",
        ],
        tmp_path,
        env,
    )
    package_file, schemas, pipelines, navsim_config = (Path(line) for line in out.split())
    venv = bin_dir.parent
    assert (navsim_config.parent / "agent" / "dawn_agent.yaml").is_file()  # NAVSIM's hydra agent config
    for path in (package_file, schemas, pipelines, navsim_config):
        assert venv in path.parents, f"{path} is not inside the fresh environment"
        assert root not in path.parents, f"{path} comes from the source tree"
    for installed_dir, source_dir, pattern in (
        (schemas, root / "schemas", "*.json"),
        (pipelines, root / "pipelines", "*.toml"),
    ):
        names = sorted(p.name for p in source_dir.glob(pattern))
        assert names and sorted(p.name for p in installed_dir.glob(pattern)) == names
        for name in names:
            assert (installed_dir / name).read_bytes() == (source_dir / name).read_bytes(), name


def test_wheel_converts_indexes_validates_and_finds_pipelines(installed, tmp_path):
    bin_dir, env = installed
    data_cli, model_cli = str(bin_dir / "dawn-data"), str(bin_dir / "dawn-model")
    run(
        [data_cli, "synth", "navsim", "--out", "raw", "--logs", "2", "--seconds", "9", "--seed", "1"],
        tmp_path,
        env,
    )
    out = run(
        [data_cli, "convert", "navsim", "--src", "raw", "--out", "data", "--size", "128x64"], tmp_path, env
    )
    assert "wrote 2 logs, 36 frames" in out
    out = run([data_cli, "index", "data", "--history", "4", "--future", "12"], tmp_path, env)
    assert "wrote 6 windows" in out  # 18 frames per log: anchors 3 and 4 and 5
    assert run([data_cli, "validate", "data"], tmp_path, env).strip() == "data: valid"
    out = run([model_cli, "info", "--pipeline", "paper_navsim"], tmp_path, env)
    assert "442,836,740" in out  # total at inference of the paper configuration (README)
