"""End to end through the command line: synth -> convert -> index -> validate, per source format,
against the procedural world's ground truth; and bad input -> exit 1, one line, nothing written."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dawn_data.dataset import Dataset
from dawn_data.synth.world import simulate_log
from tests.fixtures.data_cli import assert_bad_input, run

SECONDS = 10.0


@pytest.fixture(scope="module")
def corpora(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("raw")
    out = {}
    for source in ("nuscenes", "navsim"):
        code, text = run(
            "synth", source, "--out", root / source, "--logs", 2, "--seconds", SECONDS, "--seed", 3
        )
        assert code == 0, text
        out[source] = root / source
    return out


def world_log(first_x: float, first_y: float, logs: int = 2):
    """The simulate_log(seed, index) a converted log came from: the one starting where it starts."""
    sims = [simulate_log(3, i, SECONDS) for i in range(logs)]
    return min(sims, key=lambda s: np.hypot(s.ego[0, 0] - first_x, s.ego[0, 1] - first_y))


def assert_matches_world(ds: Dataset) -> None:
    for log_id in ds.log_ids:
        frames = ds.frames(log_id=log_id).sort("frame_index")
        sim = world_log(frames["ego_x"][0], frames["ego_y"][0])
        steps = np.rint((frames["timestamp_us"].to_numpy() - sim.t_us[0]) / 1e6 * sim.hz).astype(int)
        np.testing.assert_array_equal(steps, 5 * np.arange(len(steps)))  # 10 Hz world, 2 Hz dataset
        for col, k in (("ego_x", 0), ("ego_y", 1)):
            assert np.abs(frames[col].to_numpy() - sim.ego[steps, k]).max() < 0.01, col
        yaw_err = np.angle(np.exp(1j * (frames["ego_yaw"].to_numpy() - sim.ego[steps, 3])))
        assert np.abs(yaw_err).max() < 1e-3
        for k in range(0, len(steps), 3):
            got = frames["agents"][k].to_list()
            truth = sim.agents_at(steps[k])
            assert got and len(got) == len(truth)
            for a in got:
                err = min(
                    max(
                        abs(a["x"] - g.x),
                        abs(a["y"] - g.y),
                        abs(a["z"] - g.z),
                        abs(a["length"] - g.length),
                        abs(a["width"] - g.width),
                        abs(a["height"] - g.height),
                    )
                    for g in truth
                )
                assert err < 0.01, (log_id, k, a)


@pytest.mark.parametrize("source", ["nuscenes", "navsim"])
def test_synth_convert_index_validate(corpora, source, tmp_path):
    out = tmp_path / "ds"
    code, text = run("convert", source, "--src", corpora[source], "--out", out, "--workers", 2)
    assert code == 0, text
    assert "wrote 2 logs, 40 frames" in text
    code, text = run("index", out)
    assert code == 0 and "wrote 10 windows" in text, text  # 20 frames - (4 + 12) + 1 = 5 per log
    code, text = run("validate", out)
    assert code == 0 and "valid" in text, text
    ds = Dataset(out)
    assert_matches_world(ds)
    assert ds.image_size == (512, 256)
    assert ds.read_video(ds.log_ids[0], [0, 19]).shape == (2, 256, 512, 3)
    assert all(ds.logs["has_map"]) and ds.map_polygons(ds.log_ids[0])
    assert set(ds.logs["split"]) <= {"train", "val", "test"}
    commands = ds.frames(columns=["driving_command"])["driving_command"]
    assert commands.null_count() == 0 and set(commands.unique()) <= {0, 1, 2, 3}
    code, text = run("info", out)
    assert code == 0 and "frames 40" in text and "per 1,000 frames" in text
    code, text = run("preview", out, "--log", ds.log_ids[0], "--out", tmp_path / "p.png")
    assert code == 0 and (tmp_path / "p.png").stat().st_size > 10_000


def test_official_devkit_loads_synth(corpora):
    code = (
        f"from nuscenes.nuscenes import NuScenes; n = NuScenes('v1.0-mini', r'{corpora['nuscenes']}', "
        "verbose=False); print(len(n.scene), len(n.sample))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["2", str(2 * int(SECONDS * 2))]


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_nuscenes_missing_table(corpora, tmp_path):
    src = _copy(corpora["nuscenes"], tmp_path / "src")
    (src / "v1.0-mini" / "sample_annotation.json").unlink()
    assert_bad_input("nuscenes", src, tmp_path / "out", "sample_annotation.json")


def test_nuscenes_corrupt_jpeg(corpora, tmp_path):
    src = _copy(corpora["nuscenes"], tmp_path / "src")
    jpg = sorted((src / "samples" / "CAM_FRONT").glob("*.jpg"))[3]
    jpg.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    assert_bad_input("nuscenes", src, tmp_path / "out", jpg.name)


def _first_pickle(src: Path) -> Path:
    return sorted((src / "navsim_logs").rglob("*.pkl"))[0]


def test_navsim_truncated_pickle(corpora, tmp_path):
    src = _copy(corpora["navsim"], tmp_path / "src")
    pkl = _first_pickle(src)
    pkl.write_bytes(pkl.read_bytes()[: pkl.stat().st_size // 2])
    assert_bad_input("navsim", src, tmp_path / "out", pkl.name)


class _Evil:
    def __reduce__(self):
        return (subprocess.call, (["touch", "/tmp/dawn-pwned"],))


def test_navsim_pickle_importing_outside_allow_list(corpora, tmp_path):
    src = _copy(corpora["navsim"], tmp_path / "src")
    pkl = _first_pickle(src)
    pkl.write_bytes(pickle.dumps([{"token": _Evil()}]))
    assert_bad_input("navsim", src, tmp_path / "out", pkl.name)
    assert not Path("/tmp/dawn-pwned").exists()


def test_navsim_data_path_escaping_sensor_root(corpora, tmp_path):
    from dawn_data.safe_pickle import load_pickle

    src = _copy(corpora["navsim"], tmp_path / "src")
    pkl = _first_pickle(src)
    frames = load_pickle(pkl)
    frames[2]["cams"]["CAM_F0"]["data_path"] = "../../../../etc/passwd"
    pkl.write_bytes(pickle.dumps(frames))
    assert_bad_input("navsim", src, tmp_path / "out", pkl.name)


def test_usage_errors_exit_2(tmp_path):
    assert run("convert", "nosuchsource", "--src", tmp_path, "--out", tmp_path / "o")[0] == 2
    assert run("convert", "navsim", "--out", tmp_path / "o")[0] == 2
    code, text = run("validate", tmp_path)
    assert code == 1 and "info.json" in text
