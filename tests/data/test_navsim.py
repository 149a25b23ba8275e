"""NAVSIM / OpenScene: the synthetic writer, the allow-list unpickler and the source reader."""

from __future__ import annotations

import math
import os
import pickle
import re
import shutil
import sqlite3
import struct
import sys
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dawn_data.commands import commands_from_path
from dawn_data.errors import DawnDataError
from dawn_data.kinematics import causal_yaw_rate, seconds
from dawn_data.safe_pickle import load_pickle, loads_pickle, resolve_allowed
from dawn_data.sources import get_source
from dawn_data.sources.navsim import NavsimSource, split_of_folder
from dawn_data.synth import get_writer, render
from dawn_data.synth.navsim_format import CAMERAS, log_name, split_of, write
from dawn_data.synth.world import simulate_log

SEED, LOGS, SECONDS = 7, 3, 6.0
FRAMES = int(SECONDS * 2)
NUPLAN_CLASSES = {
    "vehicle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
}
WORLD_TO_NUPLAN = {"vehicle.car": "vehicle", "vehicle.truck": "vehicle", "vehicle.bus.rigid": "vehicle"}
LOG_NAME = re.compile(r"^\d{4}\.\d{2}\.\d{2}\.\d{2}\.\d{2}\.\d{2}_veh-\d{2}_\d{5}_\d{5}$")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("navsim") / "corpus"
    get_writer("navsim")(root, logs=LOGS, seconds=SECONDS, seed=SEED)
    return root


@pytest.fixture(scope="module")
def sims() -> dict[str, object]:
    """World ground truth by OpenScene log name."""
    out = {}
    for i in range(LOGS):
        sim = simulate_log(SEED, i, SECONDS, 10.0)
        out[log_name(sim, SEED, FRAMES)] = sim
    return out


def _pickles(root: Path) -> list[Path]:
    return sorted((root / "navsim_logs").glob("*/*.pkl"))


def _gpkg_polygons(path: Path, table: str) -> list[shapely.Geometry]:
    """Decode a GeoPackage feature table by hand: 'GP' header with an xy envelope, then WKB."""
    con = sqlite3.connect(path)
    try:
        out = []
        for (blob,) in con.execute(f'SELECT geom FROM "{table}" ORDER BY fid'):
            assert blob[:2] == b"GP" and blob[2] == 0
            assert blob[3] & 1 and (blob[3] >> 1) & 0b111 == 1  # little-endian, [minx, maxx, miny, maxy]
            srs_id, minx, maxx, miny, maxy = struct.unpack("<i4d", blob[4:40])
            geom = shapely.from_wkb(blob[40:])
            assert srs_id == -1
            np.testing.assert_allclose(geom.bounds, (minx, miny, maxx, maxy))
            out.append(geom)
        return out
    finally:
        con.close()


# ---------------------------------------------------------------------------------------------
# Writer


def test_layout_and_splits(corpus, sims):
    logs = {p.parent.name: [] for p in _pickles(corpus)}
    for p in _pickles(corpus):
        logs[p.parent.name].append(p.stem)
    assert sorted(logs) == ["test", "trainval"]
    assert len(logs["trainval"]) == 2 and len(logs["test"]) == 1
    assert sorted(logs["trainval"] + logs["test"]) == sorted(sims)
    assert all(LOG_NAME.match(n) for n in sims)
    # the test split holds the last log
    last = simulate_log(SEED, LOGS - 1, SECONDS, 10.0)
    assert logs["test"] == [log_name(last, SEED, FRAMES)]
    assert (corpus / "maps" / last.map_location / "9.17.1937" / "map.gpkg").is_file()


@pytest.mark.parametrize("logs, n_test", [(1, 0), (2, 1), (3, 1), (4, 1), (8, 2), (10, 2), (12, 3)])
def test_split_sizes(logs, n_test):
    splits = [split_of(i, logs) for i in range(logs)]
    assert splits.count("test") == n_test
    assert splits == ["trainval"] * (logs - n_test) + ["test"] * n_test


@pytest.mark.parametrize("logs, test_logs", [(4, 0), (4, 3), (60, 30)])
def test_split_with_test_logs(logs, test_logs):
    splits = [split_of(i, logs, test_logs) for i in range(logs)]
    assert splits == ["trainval"] * (logs - test_logs) + ["test"] * test_logs


def test_more_test_logs_leave_the_training_logs_as_they_were(tmp_path, corpus):
    held_out = tmp_path / "held-out"
    write(held_out, logs=LOGS, seconds=SECONDS, seed=SEED, test_logs="2")
    split = {p.stem: p.parent.name for p in _pickles(held_out)}
    default = {p.stem: p for p in _pickles(corpus)}
    assert sorted(split) == sorted(default)
    assert sorted(split.values()) == ["test", "test", "trainval"]
    (train,) = [name for name, s in split.items() if s == "trainval"]
    assert default[train].parent.name == "trainval"
    pkl = held_out / "navsim_logs" / "trainval" / f"{train}.pkl"
    assert pkl.read_bytes() == default[train].read_bytes()
    images = (corpus / "sensor_blobs" / "trainval" / train).rglob("*.jpg")
    blobs = sorted(p.relative_to(corpus) for p in images)
    assert blobs and all((held_out / b).read_bytes() == (corpus / b).read_bytes() for b in blobs)


@pytest.mark.parametrize(
    "value, message", [("a", "whole number"), ("3", "at least one"), ("-1", "at least one")]
)
def test_bad_test_logs_are_refused_before_anything_is_written(tmp_path, value, message):
    with pytest.raises(ValueError, match=message):
        write(tmp_path / "corpus", logs=LOGS, seconds=SECONDS, seed=SEED, test_logs=value)
    assert not list(tmp_path.iterdir())


def test_frame_fields(corpus, sims):
    for pkl in _pickles(corpus):
        frames = load_pickle(pkl)
        sim = sims[pkl.stem]
        assert isinstance(frames, list) and len(frames) == FRAMES
        t = [f["timestamp"] for f in frames]
        assert all(type(v) is int for v in t) and t == [int(v) for v in sim.t_us[::5]]
        assert len({f["token"] for f in frames}) == FRAMES
        for k, f in enumerate(frames):
            assert re.fullmatch(r"[0-9a-f]{16}", f["token"])
            assert f["log_name"] == pkl.stem and f["frame_idx"] == k
            assert f["scene_token"] == frames[0]["scene_token"]
            assert f["map_location"] == sim.map_location
            assert f["roadblock_ids"] and all(isinstance(r, str) for r in f["roadblock_ids"])
            assert f["sample_prev"] == (frames[k - 1]["token"] if k else None)
            assert f["sample_next"] == (frames[k + 1]["token"] if k + 1 < FRAMES else None)
            t3, q = f["ego2global_translation"], f["ego2global_rotation"]
            assert t3.shape == (3,) and t3.dtype == np.float64 and q.shape == (4,)
            assert math.isclose(float(np.linalg.norm(q)), 1.0, abs_tol=1e-12)
            E2G = f["ego2global"]
            assert E2G.shape == (4, 4)
            np.testing.assert_allclose(E2G[:3, 3], t3)
            yaw = 2 * math.atan2(q[3], q[0])
            np.testing.assert_allclose(E2G[:2, 0], [math.cos(yaw), math.sin(yaw)], atol=1e-12)
            np.testing.assert_allclose(f["lidar2global"], E2G @ f["lidar2ego"])
            assert f["lidar2ego_translation"].shape == (3,) and len(f["lidar2ego_rotation"]) == 4
            assert f["lidar_path"].startswith(f"{pkl.stem}/MergedPointCloud/")
            assert len(f["ego_dynamic_state"]) == 4 and f["can_bus"].shape == (18,)
            cmd = f["driving_command"]
            assert cmd.shape == (4,) and np.issubdtype(cmd.dtype, np.integer) and cmd.sum() == 1
            assert sorted(f["cams"]) == sorted(CAMERAS)
            for name, cam in f["cams"].items():
                assert cam["data_path"].startswith(f"{pkl.stem}/{name}/") and cam["data_path"].endswith(
                    ".jpg"
                )
                assert (corpus / "sensor_blobs" / pkl.parent.name / cam["data_path"]).is_file()
                R = cam["sensor2lidar_rotation"]
                assert R.shape == (3, 3) and cam["sensor2lidar_translation"].shape == (3,)
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
                assert cam["cam_intrinsic"].shape == (3, 3) and cam["distortion"].shape == (5,)
            anns = f["anns"]
            n = len(sim.agents_at(5 * k))
            assert n > 0
            assert anns["gt_boxes"].shape == (n, 7) and anns["gt_boxes"].dtype == np.float64
            assert anns["gt_names"].shape == (n,) and anns["gt_names"].dtype.kind == "U"
            assert set(anns["gt_names"]) <= NUPLAN_CLASSES
            for a, got in zip(sim.agents_at(5 * k), anns["gt_names"]):
                assert got == WORLD_TO_NUPLAN.get(a.category, got)
            assert anns["gt_velocity_3d"].shape == (n, 3)
            assert len(anns["track_tokens"]) == n and len(set(anns["instance_tokens"])) == n


def test_images_match_intrinsics(corpus):
    pkl = _pickles(corpus)[0]
    f = load_pickle(pkl)[0]
    for name, cam in f["cams"].items():
        img = cv2.imread(str(corpus / "sensor_blobs" / pkl.parent.name / cam["data_path"]))
        w, h = (960, 540) if name == "CAM_F0" else (320, 180)
        assert img.shape == (h, w, 3)
        np.testing.assert_allclose(cam["cam_intrinsic"][:2, 2], [w / 2, h / 2])
    # cameras look in eight different directions: their optical axes in the lidar frame differ
    axes = np.array([c["sensor2lidar_rotation"][:, 2] for c in f["cams"].values()])
    cosines = axes @ axes.T
    assert np.all(cosines[~np.eye(8, dtype=bool)] < 0.99)


def test_writer_is_deterministic_and_atomic(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    write(a, logs=2, seconds=2.0, seed=3)
    write(b, logs=2, seconds=2.0, seed=3)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert len(files) == 2 * 4 * 8 + 2 + 1
    assert all((a / p).read_bytes() == (b / p).read_bytes() for p in files)
    write(c, logs=2, seconds=2.0, seed=4)
    assert {p.name for p in (c / "navsim_logs").rglob("*.pkl")}.isdisjoint(
        {p.name for p in (a / "navsim_logs").rglob("*.pkl")}
    )
    # rewriting in place replaces the corpus and leaves no temporary folder beside it
    write(a, logs=1, seconds=2.0, seed=3)
    assert len(list((a / "navsim_logs").rglob("*.pkl"))) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]


def test_geopackage_holds_the_world_roads(corpus, sims):
    location = next(iter(sims.values())).map_location
    gpkg = corpus / "maps" / location / "9.17.1937" / "map.gpkg"
    con = sqlite3.connect(gpkg)
    try:
        assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        srs = {r[0] for r in con.execute("SELECT srs_id FROM gpkg_spatial_ref_sys")}
        assert {-1, 0, 4326} <= srs
        contents = dict(con.execute("SELECT table_name, data_type FROM gpkg_contents"))
        assert contents["generic_drivable_areas"] == "features" and contents["lanes_polygons"] == "features"
        columns = {
            r[0]: r[1:]
            for r in con.execute(
                "SELECT table_name, column_name, geometry_type_name FROM gpkg_geometry_columns"
            )
        }
        assert columns["generic_drivable_areas"] == ("geom", "POLYGON")
        assert columns["lanes_polygons"] == ("geom", "POLYGON")
        creators = [r[0] for r in con.execute("SELECT creator_id FROM generic_drivable_areas ORDER BY fid")]
    finally:
        con.close()
    areas = _gpkg_polygons(gpkg, "generic_drivable_areas")
    by_world = {s.name: s for s in sims.values()}
    assert sorted(creators) == sorted(by_world)
    for creator, poly in zip(creators, areas):
        truth = by_world[creator].road.drivable_area()
        assert abs(poly.area - truth.area) / truth.area < 0.01
        assert poly.symmetric_difference(truth).area / truth.area < 0.01
    lanes = _gpkg_polygons(gpkg, "lanes_polygons")
    assert len(lanes) == 2 * LOGS
    lane_area = sum(p.area for p in lanes)
    world_lanes = sum(p.area for s in sims.values() for p in s.road.lanes().values())
    assert abs(lane_area - world_lanes) / world_lanes < 0.01
    # the route of every frame names a lane group that contains the ego
    groups = _gpkg_polygons(gpkg, "lane_groups_polygons")
    for pkl in _pickles(corpus):
        for f in load_pickle(pkl):
            (rb,) = f["roadblock_ids"]
            x, y, _ = f["ego2global_translation"]
            assert groups[int(rb) - 1].buffer(0.5).contains(shapely.Point(x, y))


# ---------------------------------------------------------------------------------------------
# Source


def test_list_logs_and_splits(corpus):
    src = get_source("navsim")(corpus)
    logs = src.list_logs()
    assert logs == sorted(logs) and len(logs) == LOGS
    assert all(re.match(r"^(test|trainval)/", name) for name in logs)
    assert NavsimSource(corpus, split_dirs=["test"]).list_logs() == [n for n in logs if n.startswith("test/")]
    with pytest.raises(DawnDataError, match="split folder not found"):
        NavsimSource(corpus, split_dirs=["mini"]).list_logs()
    with pytest.raises(DawnDataError, match="unknown camera"):
        NavsimSource(corpus, camera="CAM_FRONT")
    with pytest.raises(DawnDataError, match="no navsim_logs"):
        NavsimSource(corpus / "sensor_blobs").list_logs()
    assert [split_of_folder(s) for s in ("trainval", "test", "private_test_e2e", "val", "mini")] == [
        "train",
        "test",
        "test",
        "val",
        "train",
    ]


def test_read_log_equals_world(corpus, sims):
    src = NavsimSource(corpus)
    front = render.front_camera(960, 540)
    for log in src.list_logs():
        rec = src.read_log(log)
        sim = sims[rec.log_id]
        assert rec.source == "navsim" and rec.split == ("test" if log.startswith("test/") else "train")
        start = datetime.fromtimestamp(int(sim.t_us[0]) / 1e6, tz=timezone.utc)
        assert rec.map_location == sim.map_location and rec.vehicle and rec.date == start.date().isoformat()
        assert rec.camera.name == "CAM_FRONT" and (rec.camera.width, rec.camera.height) == (960, 540)
        np.testing.assert_allclose(rec.camera.intrinsics, front.intrinsics)
        np.testing.assert_allclose(rec.camera.sensor2ego, front.sensor2ego, atol=1e-12)
        frames = list(rec.frames)
        assert len(frames) == FRAMES
        truth = sim.ego[::5]  # (F, 9) x, y, z, yaw, vx, vy, ax, ay, yaw_rate
        assert frames[0].ego_yaw_rate is None  # derived from earlier headings: the first has none
        got = np.array(
            [
                [f.ego_x, f.ego_y, f.ego_z, f.ego_yaw, f.ego_vx, f.ego_vy, f.ego_ax, f.ego_ay, f.ego_yaw_rate]
                for f in frames
            ],
            dtype=np.float64,
        )
        np.testing.assert_allclose(got[:, :3], truth[:, :3], atol=0.01)
        assert np.abs(np.angle(np.exp(1j * (got[:, 3] - truth[:, 3])))).max() < 1e-3
        np.testing.assert_allclose(got[:, 4:8], truth[:, 4:8], atol=1e-9)
        # causal derivative of the 2 Hz headings (the recorded ones and those before them)
        np.testing.assert_allclose(got[1:, 8], truth[1:, 8], atol=0.02)
        t_us = np.array([f.timestamp_us for f in frames])
        np.testing.assert_allclose(got[:, 8], causal_yaw_rate(seconds(t_us), got[:, 3]), atol=1e-12)
        expected_cmd = commands_from_path(sim.t_us[::5], truth[:, 0], truth[:, 1], truth[:, 3])
        assert [f.driving_command for f in frames] == [int(c) for c in expected_cmd]
        assert [f.timestamp_us for f in frames] == [int(t) for t in sim.t_us[::5]]
        for k, f in enumerate(frames):
            world = {a.track_id: a for a in sim.agents_at(5 * k)}
            assert sorted(a.track_id for a in f.agents) == sorted(world)
            for a in f.agents:
                w = world[a.track_id]
                assert a.category == WORLD_TO_NUPLAN.get(w.category, a.category) in NUPLAN_CLASSES
                np.testing.assert_allclose([a.x, a.y, a.z], [w.x, w.y, w.z], atol=0.01)
                np.testing.assert_allclose(
                    [a.length, a.width, a.height], [w.length, w.width, w.height], atol=0.01
                )
                assert abs(math.remainder(a.yaw - w.yaw, 2 * math.pi)) < 1e-3
                np.testing.assert_allclose([a.vx, a.vy], [w.vx, w.vy], atol=1e-6)
        image = frames[2].image()
        assert image.shape == (540, 960, 3) and image.dtype == np.uint8
        rendered = render.render(sim, 10, front)
        assert np.abs(image.astype(np.int16) - rendered.astype(np.int16)).mean() < 4.0


def test_read_log_map_is_the_cropped_drivable_area(corpus, sims):
    src = NavsimSource(corpus)
    log = src.list_logs()[0]
    rec = src.read_log(log)
    layers = {m.layer: [shapely.from_wkb(g) for g in m.wkb] for m in rec.maps}
    assert set(layers) == {"drivable_area", "lane"}
    path = shapely.LineString([(f.ego_x, f.ego_y) for f in rec.frames])
    truth = sims[rec.log_id].road.drivable_area().intersection(path.buffer(100.0))
    got = shapely.union_all(layers["drivable_area"])
    assert abs(got.area - truth.area) / truth.area < 0.01
    assert got.symmetric_difference(truth).area / truth.area < 0.01
    # other logs' roads are kilometres away and cropped out
    others = [s.road.drivable_area() for name, s in sims.items() if name != rec.log_id]
    assert all(got.intersection(o).area == 0 for o in others)
    assert NavsimSource(corpus, maps_root=corpus / "elsewhere").read_log(log).maps == []


def test_other_camera_and_lidar_mounting(corpus, sims, tmp_path):
    log = NavsimSource(corpus).list_logs()[1]
    back = NavsimSource(corpus, camera="CAM_B0").read_log(log)
    assert back.camera.name == "CAM_BACK" and (back.camera.width, back.camera.height) == (320, 180)
    np.testing.assert_allclose(back.camera.sensor2ego[:3, 2], [-1.0, 0.0, 0.0], atol=1e-12)  # looks backwards

    # Mount the lidar turned by 90 degrees and express everything lidar-relative in that frame: the
    # camera -> ego transform and the global agents must not change.
    split, name = log.split("/")
    frames = load_pickle(corpus / "navsim_logs" / split / f"{name}.pkl")
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # lidar -> ego rotation
    for f in frames:
        L2E = np.eye(4)
        L2E[:3, :3], L2E[:3, 3] = R, f["lidar2ego_translation"]
        old = f["lidar2ego"]
        f["lidar2ego"], f["lidar2ego_rotation"] = L2E, [c, 0.0, 0.0, s]
        for cam in f["cams"].values():
            S2E = old @ np.block(
                [
                    [cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"][:, None]],
                    [np.zeros((1, 3)), np.ones((1, 1))],
                ]
            )
            S2L = np.linalg.inv(L2E) @ S2E
            cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"] = S2L[:3, :3], S2L[:3, 3]
        f["anns"]["gt_velocity_3d"] = f["anns"]["gt_velocity_3d"] @ R  # rows: R^T v
    root = tmp_path / "turned"
    (root / "navsim_logs" / split).mkdir(parents=True)
    (root / "sensor_blobs").symlink_to(corpus / "sensor_blobs")
    with open(root / "navsim_logs" / split / f"{name}.pkl", "wb") as fh:
        pickle.dump(frames, fh, protocol=pickle.HIGHEST_PROTOCOL)
    a, b = NavsimSource(corpus).read_log(log), NavsimSource(root).read_log(log)
    np.testing.assert_allclose(b.camera.sensor2ego, a.camera.sensor2ego, atol=1e-12)
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_allclose(
            [[g.vx, g.vy] for g in fb.agents], [[g.vx, g.vy] for g in fa.agents], atol=1e-9
        )


# ---------------------------------------------------------------------------------------------
# Bad input


def _single_log_root(tmp_path: Path, frames: list[dict], name: str = "bad") -> Path:
    root = tmp_path / "root"
    (root / "navsim_logs" / "trainval").mkdir(parents=True)
    with open(root / "navsim_logs" / "trainval" / f"{name}.pkl", "wb") as fh:
        pickle.dump(frames, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return root


class _Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_truncated_pickle_names_the_file(corpus, tmp_path):
    data = _pickles(corpus)[0].read_bytes()
    bad = tmp_path / "navsim_logs" / "trainval" / "cut.pkl"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DawnDataError, match="truncated") as err:
        NavsimSource(tmp_path).read_log("trainval/cut")
    assert err.value.path == str(bad)


def test_pickle_importing_os_system_is_refused(tmp_path):
    bad = tmp_path / "navsim_logs" / "trainval" / "evil.pkl"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(pickle.dumps([{"token": _Exploit()}]))
    with pytest.raises(DawnDataError, match=rf"refused global {os.system.__module__}\.system") as err:
        NavsimSource(tmp_path).read_log("trainval/evil")
    assert err.value.path == str(bad)
    with pytest.raises(DawnDataError, match=r"refused global os\.system"):
        loads_pickle(b"cos\nsystem\n(S'echo pwned'\ntR.", "evil.pkl")


@pytest.mark.parametrize(
    "data_path",
    ["../../../etc/passwd.jpg", "/etc/passwd", "LOG/CAM_F0/../../../x.jpg", ".", "./", "C:/x.jpg"],
)
def test_data_path_that_escapes_sensor_blobs_or_names_no_file_is_refused(corpus, tmp_path, data_path):
    frames = load_pickle(_pickles(corpus)[0])[:2]
    frames[1]["cams"]["CAM_F0"]["data_path"] = data_path
    root = _single_log_root(tmp_path, frames)
    with pytest.raises(DawnDataError, match=re.escape(repr(data_path))) as err:
        NavsimSource(root).read_log("trainval/bad")
    assert err.value.path == str(root / "navsim_logs" / "trainval" / "bad.pkl")


def test_corrupt_jpeg_names_the_image(corpus, tmp_path):
    pkl = _pickles(corpus)[0]
    frames = load_pickle(pkl)[:2]
    root = _single_log_root(tmp_path, frames)
    blobs = root / "sensor_blobs" / "trainval"
    good, bad = (blobs / f["cams"]["CAM_F0"]["data_path"] for f in frames)
    good.parent.mkdir(parents=True)
    shutil.copy(corpus / "sensor_blobs" / pkl.parent.name / frames[0]["cams"]["CAM_F0"]["data_path"], good)
    data = good.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    rec = NavsimSource(root).read_log("trainval/bad")
    assert rec.frames[0].image().shape == (540, 960, 3)
    with pytest.raises(DawnDataError, match="JPEG") as err:
        rec.frames[1].image()
    assert err.value.path == str(bad)
    bad.write_bytes(b"\xff\xd8" + bytes(200) + b"\xff\xd9")  # markers right, content garbage
    with pytest.raises(DawnDataError, match="JPEG") as err:
        rec.frames[1].image()
    good.write_bytes(b"not a jpeg")  # the first image is read for the camera size
    with pytest.raises(DawnDataError, match="JPEG") as err:
        NavsimSource(root).read_log("trainval/bad")
    assert err.value.path == str(good)


def test_malformed_frames_name_the_pickle(corpus, tmp_path):
    frames = load_pickle(_pickles(corpus)[0])[:2]
    del frames[1]["ego2global_rotation"]
    root = _single_log_root(tmp_path, frames)
    with pytest.raises(DawnDataError, match="ego2global_rotation") as err:
        NavsimSource(root).read_log("trainval/bad")
    assert err.value.path.endswith("bad.pkl")
    with pytest.raises(DawnDataError, match="list of frame dicts"):
        NavsimSource(_single_log_root(tmp_path / "b", {"not": "a list"})).read_log("trainval/bad")  # type: ignore[arg-type]
    with pytest.raises(DawnDataError, match="SPLIT/LOG"):
        NavsimSource(corpus).read_log("../navsim_logs")


def test_bad_geopackage_names_the_map(corpus, tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    for part in ("navsim_logs", "sensor_blobs"):
        (root / part).symlink_to(corpus / part)
    shutil.copytree(corpus / "maps", root / "maps")
    (gpkg,) = (root / "maps").rglob("map.gpkg")
    log = NavsimSource(root).list_logs()[0]
    con = sqlite3.connect(gpkg)
    con.execute("UPDATE gpkg_geometry_columns SET srs_id = 4326")
    con.commit()
    con.close()
    with pytest.raises(DawnDataError, match="geographic coordinates") as err:
        NavsimSource(root).read_log(log)
    assert err.value.path == str(gpkg)
    gpkg.write_bytes(b"SQLite format 3\x00" + bytes(100))
    with pytest.raises(DawnDataError, match="GeoPackage") as err:
        NavsimSource(root).read_log(log)
    assert err.value.path == str(gpkg)


# ---------------------------------------------------------------------------------------------
# Allow-list unpickler


def test_numpy2_module_paths_are_accepted():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    data = pickle.dumps({"a": arr, "s": np.float64(2.5)}, protocol=0)
    assert b"numpy.core.multiarray" in data
    moved = data.replace(b"numpy.core.multiarray", b"numpy._core.multiarray")
    out = loads_pickle(moved)
    np.testing.assert_array_equal(out["a"], arr)
    assert out["a"].dtype == np.float32 and out["s"] == 2.5
    assert resolve_allowed("numpy._core.numeric", "_frombuffer") is not None
    assert resolve_allowed("numpy.core.numeric", "_frombuffer") is not None
    for refused in (
        ("builtins", "eval"),
        ("builtins", "getattr"),
        ("numpy", "load"),
        ("numpy.core.multiarray", "fromfile"),
        ("numpy.testing", "assert_equal"),
        ("subprocess", "Popen"),
    ):
        assert resolve_allowed(*refused) is None


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=False),
    st.text(max_size=8),
    st.binary(max_size=8),
)
_arrays = st.builds(
    lambda shape, dtype, seed: np.random.default_rng(seed).integers(-100, 100, size=shape).astype(dtype),
    st.lists(st.integers(0, 3), max_size=3).map(tuple),
    st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.uint16, np.bool_]),
    st.integers(0, 2**32 - 1),
)
_leaves = st.one_of(_scalars, _arrays, st.builds(np.float32, st.floats(-1e6, 1e6, width=32)))
_values = st.recursive(
    _leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.text(max_size=6), inner, max_size=4),
        st.lists(inner, max_size=3).map(tuple),
    ),
    max_leaves=12,
)


def _assert_same(a: object, b: object) -> None:
    assert type(a) is type(b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    else:
        assert a == b


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(value=_values, protocol=st.integers(0, pickle.HIGHEST_PROTOCOL))
def test_load_pickle_round_trips_plain_data(value, protocol):
    _assert_same(loads_pickle(pickle.dumps(value, protocol=protocol)), value)


_identifier = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,11}", fullmatch=True)


def _short_unicode(s: str) -> bytes:
    raw = s.encode()
    return b"\x8c" + bytes([len(raw)]) + raw


@settings(max_examples=80, deadline=None)
@given(
    module=st.lists(_identifier, min_size=1, max_size=3).map(".".join), name=_identifier, stack=st.booleans()
)
def test_non_allow_listed_globals_are_refused(module, name, stack):
    if resolve_allowed(module, name) is not None:
        return
    before = set(sys.modules)
    if stack:  # protocol 4: STACK_GLOBAL
        data = b"\x80\x04" + _short_unicode(module) + _short_unicode(name) + b"\x93."
    else:  # protocol 0: GLOBAL
        data = b"c" + module.encode() + b"\n" + name.encode() + b"\n."
    with pytest.raises(DawnDataError, match=re.escape(f"refused global {module}.{name}")) as err:
        loads_pickle(data, "x.pkl")
    assert err.value.path == "x.pkl"
    assert set(sys.modules) - before == set()  # refused before anything was imported


def test_without_ego_dynamic_state_dynamics_are_causal_derivatives_of_the_poses(corpus, sims, tmp_path):
    root = tmp_path / "no-dynamics"
    shutil.copytree(corpus, root)
    pkl = _pickles(root)[0]
    frames = load_pickle(pkl)
    for f in frames:
        del f["ego_dynamic_state"]
    with open(pkl, "wb") as fh:
        pickle.dump(frames, fh)
    log = f"{pkl.parent.name}/{pkl.stem}"
    rec = NavsimSource(root).read_log(log)
    got = list(rec.frames)
    truth = sims[rec.log_id].ego[::5]
    assert got[0].ego_vx is None and got[1].ego_vx is not None  # no past, then one earlier pose
    assert got[1].ego_ax is None and got[2].ego_ax is not None  # acceleration needs two
    vx = np.array([f.ego_vx for f in got[2:]])
    assert np.abs(vx - truth[2:, 4]).max() < 0.1  # 2 cm/s on this corpus
