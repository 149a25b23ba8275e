"""nuScenes conversion in parallel: the tables load once, in the converting process, and the records
it reads are converted by workers that never load the devkit."""

from __future__ import annotations

import hashlib
import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from shapely import wkb as shapely_wkb
from shapely.geometry import LineString

from dawn_data.convert import ConvertOptions, convert
from dawn_data.jpeg import JpegImage
from dawn_data.sources.nuscenes import MAP_BUFFER_M, NuScenesSource
from dawn_data.synth import nuscenes_format

pytest.importorskip("nuscenes")
from nuscenes.map_expansion.map_api import NuScenesMap  # noqa: E402

LOGS, SECONDS, SEED = 3, 6.0, 4
SIZE = (320, 180)
OPTIONS = ConvertOptions(width=256, height=128)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nuscenes-workers") / "synth"
    nuscenes_format.write(out, logs=LOGS, seconds=SECONDS, seed=SEED, image_size=SIZE)
    return out


def devkit_map_layers(root: Path, location: str, x, y) -> list[tuple[str, list[bytes]]]:
    """The map layers of an ego path the devkit's own way: a patch query over every record, each
    polygon extracted, repaired if invalid and clipped to the buffered path."""
    nmap = NuScenesMap(dataroot=str(root), map_name=location)
    region = LineString(list(zip(x, y))).buffer(MAP_BUFFER_M)
    records = nmap.get_records_in_patch(region.bounds, ["drivable_area", "lane"], mode="intersect")
    out = []
    for layer, tokens in records.items():
        wkb = []
        for token in tokens:
            record = nmap.get(layer, token)
            for pt in record["polygon_tokens"] if layer == "drivable_area" else [record["polygon_token"]]:
                polygon = nmap.extract_polygon(pt)
                polygon = polygon if polygon.is_valid else polygon.buffer(0)
                clipped = polygon.intersection(region)
                if not clipped.is_empty and clipped.area > 0:
                    wkb.append(clipped.wkb)
        if wkb:
            out.append((layer, wkb))
    return out


def test_map_layers_equal_the_devkit_patch_query(corpus: Path) -> None:
    src = NuScenesSource(corpus)
    for log in src.list_logs():
        rec = src.read_log(log)
        x = [f.ego_x for f in rec.frames]
        y = [f.ego_y for f in rec.frames]
        got = [(m.layer, m.wkb) for m in rec.maps]
        assert got == devkit_map_layers(corpus, rec.map_location, x, y)
        assert {layer for layer, _ in got} == {"drivable_area", "lane"}
        assert shapely_wkb.loads(got[0][1][0]).area > 0


def test_a_worker_converts_the_record_without_the_devkit(corpus: Path, tmp_path: Path) -> None:
    rec = NuScenesSource(corpus).read_log("scene-0061")
    assert all(isinstance(f.image, JpegImage) for f in rec.frames)
    data = pickle.dumps(rec)
    assert b"nuscenes.nuscenes" not in data and b"NuScenesSource" not in data
    (tmp_path / "record.pkl").write_bytes(data)
    # The worker's interpreter cannot import the devkit at all: any use of it fails the run.
    code = f"""
import sys, pickle
from pathlib import Path
sys.modules["nuscenes"] = None
from dawn_data.convert import ConvertOptions, convert_log
from dawn_data.writer import LogParts
record = pickle.loads(Path({str(tmp_path / "record.pkl")!r}).read_bytes())
summary = convert_log(record, LogParts(Path({str(tmp_path / "staging")!r}), record.log_id),
                      ConvertOptions(width=256, height=128), "scene-0061")
print(summary["frames"], "nuscenes" in sys.modules and sys.modules["nuscenes"] is not None)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path.cwd())
    assert out.returncode == 0, out.stderr
    frames, devkit_loaded = out.stdout.split()
    assert int(frames) == len(rec.frames) and devkit_loaded == "False"


def _digest(root: Path) -> dict[str, str]:
    """Every file's hash; info.json without its creation time."""
    out = {}
    for p in root.rglob("*"):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "info.json":
                info = json.loads(data)
                info.pop("created_utc")
                data = json.dumps(info, sort_keys=True).encode()
            out[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
    return out


def test_two_and_three_workers_give_the_bytes_of_one(corpus: Path, tmp_path: Path) -> None:
    serial = convert("nuscenes", corpus, tmp_path / "w1", options=OPTIONS, workers=1)
    expect = _digest(tmp_path / "w1")
    for workers in (2, 3):
        summary = convert("nuscenes", corpus, tmp_path / f"w{workers}", options=OPTIONS, workers=workers)
        assert (summary.logs, summary.frames) == (serial.logs, serial.frames) == (LOGS, serial.frames)
        assert _digest(tmp_path / f"w{workers}") == expect
