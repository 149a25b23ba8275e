"""Causality of the converted frames: a log cut after frame k converts to the same first k + 1 rows.

Every source is written by its synthetic writer in the real on-disk format, then cut in that
format (tests/fixtures/source_cuts.py: samples, pickles, JSON lines, meta lists, MCAP messages) after
several frames, including the frame just before the drive's largest change of acceleration or
turn rate. Each kept frame must convert to the same value in every column. The only exemption
is a column the schema marks as derived from the future for that source (nuScenes' driving
command, by the ST-P3 / UniAD convention).
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from dawn_data.convert import ConvertOptions, frame_rows, select_frames
from dawn_data.schema import command_convention, field_names, provenance, schema_document
from dawn_data.sources import SOURCES, get_source
from dawn_data.synth import get_writer
from tests.fixtures import source_cuts

SECONDS = 10.0
OPTIONS = ConvertOptions()


def future_columns(source: str) -> set[str]:
    """Columns the frames schema marks as derived from the recorded future for `source`."""
    return {column for column, kinds in provenance(source).items() if "future" in kinds}


@pytest.mark.parametrize("source", sorted(SOURCES))
def test_the_schema_states_every_columns_provenance_for_every_source(source):
    kinds = set(schema_document("frames")["provenance"]["kinds"])
    prov = provenance(source)
    assert list(prov) == field_names("frames")
    assert all(v and set(v) <= kinds for v in prov.values()), prov
    # the community convention is the only look-ahead: nuScenes' command, nothing else anywhere
    assert future_columns(source) == ({"driving_command"} if source == "nuscenes" else set())
    assert command_convention(source)


def convert_rows(source: str, root: Path, log: str, options: dict) -> list[dict]:
    """The frames-table rows the converter writes for one log (without encoding its video)."""
    record = get_source(source)(root, **options).read_log(log)
    frames, _ = select_frames(record, OPTIONS)
    return frame_rows(record.log_id, frames, "train").to_pylist()


def change_frame(rows: list[dict]) -> int:
    """The frame just before the largest change of acceleration or turn rate along the recorded path."""
    t = np.array([r["timestamp_us"] for r in rows]) * 1e-6
    xy = np.array([[r["ego_x"], r["ego_y"]] for r in rows])
    yaw = np.unwrap([r["ego_yaw"] for r in rows])
    speed = np.hypot(*np.diff(xy, axis=0).T) / np.diff(t)
    acc = np.diff(speed) / np.diff(t)[1:]
    turn = np.diff(yaw) / np.diff(t)
    change = np.abs(np.diff(acc)) + 10.0 * np.abs(np.diff(turn))[1:]
    return int(np.argmax(change)) + 1


def cut_frames(rows: list[dict]) -> list[int]:
    n = len(rows)
    return sorted({2, change_frame(rows), n // 2, n - 2})


# ---------------------------------------------------------------------------------------------
# Corpora (one log each, SECONDS long)


@pytest.fixture(scope="module")
def corpora(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("causality")
    out = {}
    get_writer("nuscenes")(base / "nuscenes", logs=1, seconds=SECONDS, seed=4, image_size=(320, 180))
    out["nuscenes"] = base / "nuscenes"
    shutil.copytree(out["nuscenes"], base / "nuscenes-no-can", ignore=shutil.ignore_patterns("can_bus"))
    out["nuscenes-no-can"] = base / "nuscenes-no-can"
    get_writer("navsim")(base / "navsim", logs=1, seconds=SECONDS, seed=0)
    out["navsim"] = base / "navsim"
    shutil.copytree(out["navsim"], base / "navsim-no-dynamics")
    for pkl in (base / "navsim-no-dynamics" / "navsim_logs").glob("*/*.pkl"):
        with open(pkl, "rb") as f:
            frames = pickle.load(f)
        for fr in frames:
            fr.pop("ego_dynamic_state")
        with open(pkl, "wb") as f:
            pickle.dump(frames, f)
    out["navsim-no-dynamics"] = base / "navsim-no-dynamics"
    # scenario worlds: lights, crossings, hazard and cut-in cars change nothing about causality
    get_writer("navsim")(base / "navsim-light", logs=1, seconds=SECONDS, seed=2, scenarios="light")
    out["navsim-light"] = base / "navsim-light"
    get_writer("nuscenes")(
        base / "nuscenes-pedestrian",
        logs=1,
        seconds=SECONDS,
        seed=2,
        image_size=(320, 180),
        scenarios="pedestrian",
    )
    out["nuscenes-pedestrian"] = base / "nuscenes-pedestrian"
    get_writer("covla")(base / "covla", logs=1, seconds=SECONDS, seed=0, image_size=(192, 120))
    out["covla"] = base / "covla"
    get_writer("drivingdojo")(base / "drivingdojo", logs=1, seconds=SECONDS, seed=0, image_size=(160, 96))
    out["drivingdojo"] = base / "drivingdojo"
    for flavour in ("json", "ros2", "protobuf", "ros1"):
        get_writer("mcap")(
            base / f"mcap-{flavour}", logs=1, seconds=SECONDS, seed=0, flavour=flavour, image_size=(96, 54)
        )
        out[f"mcap-{flavour}"] = base / f"mcap-{flavour}"
    return out


def _cut(source: str, root: Path, dst: Path, log: str, row: dict) -> Path:
    if source == "nuscenes":
        return source_cuts.cut_nuscenes(root, dst, log, row["timestamp_us"])
    if source == "navsim":
        return source_cuts.cut_navsim(root, dst, log, row["timestamp_us"])
    if source == "covla":
        return source_cuts.cut_covla(root, dst, log, int(row["source_token"].rsplit("/", 1)[1]))
    if source == "drivingdojo":
        index = int(Path(row["source_token"]).stem)
        return source_cuts.cut_drivingdojo(root, dst, log, index)
    if source == "mcap":
        return source_cuts.cut_mcap(root, dst, log, row["timestamp_us"])
    raise KeyError(source)


CASES = [
    # (corpus, source, source options)
    ("nuscenes", "nuscenes", {}),
    ("nuscenes-no-can", "nuscenes", {}),
    ("navsim", "navsim", {}),
    ("navsim-no-dynamics", "navsim", {}),
    ("navsim-light", "navsim", {}),
    ("nuscenes-pedestrian", "nuscenes", {}),
    ("covla", "covla", {}),
    ("covla", "covla", {"yaw": "yaw_rate"}),
    ("covla", "covla", {"yaw": "steering"}),
    ("covla", "covla", {"pose": "ecef"}),
    ("drivingdojo", "drivingdojo", {}),
    ("mcap-json", "mcap", {}),
    ("mcap-ros2", "mcap", {}),
    ("mcap-ros2", "mcap", {"velocity": "poses"}),
    ("mcap-protobuf", "mcap", {}),
    ("mcap-ros1", "mcap", {}),
    ("mcap-ros1", "mcap", {"velocity": "poses"}),
]


@pytest.mark.parametrize(("corpus", "source", "options"), CASES, ids=lambda v: str(v) if v else "default")
def test_a_log_cut_after_frame_k_converts_to_the_same_first_rows(corpora, tmp_path, corpus, source, options):
    root = corpora[corpus]
    log = get_source(source)(root, **options).list_logs()[0]
    full = convert_rows(source, root, log, options)
    assert len(full) >= 15
    columns = [c for c in field_names("frames") if c not in future_columns(source)]
    failures = []
    for k in cut_frames(full):
        cut_root = _cut(source, root, tmp_path / f"cut-{k}", log, full[k])
        cut = convert_rows(source, cut_root, log, options)
        problem = source_cuts.first_difference(full[: k + 1], cut, columns)
        if problem is None and len(cut) != k + 1:
            problem = f"the cut log converts to {len(cut)} frames, {k + 1} expected"
        if problem:
            failures.append(f"cut after frame {k}: {problem}")
    assert not failures, "\n".join(failures)


def test_an_mcap_video_frame_decodes_from_its_past_only(corpora, tmp_path):
    """H.264 frames decode from their keyframe forwards: the cut recording gives the same pixels."""
    root = corpora["mcap-protobuf"]
    log = get_source("mcap")(root).list_logs()[0]
    full = get_source("mcap")(root).read_log(log).frames
    # camera frame 12, the second keyframe, is frame 11 here (the first image has no pose before it)
    for k in (3, 10, 11, 12, len(full) - 2):
        cut_root = source_cuts.cut_mcap(root, tmp_path / f"cut-{k}", log, full[k].timestamp_us)
        cut = get_source("mcap")(cut_root).read_log(log).frames
        assert len(cut) == k + 1
        for j in sorted({0, max(k - 1, 0), k}):
            assert np.array_equal(cut[j].image(), full[j].image()), (k, j)
