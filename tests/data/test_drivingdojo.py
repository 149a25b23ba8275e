"""DrivingDojo: the synthetic corpus in the release's on-disk format, and the reader that converts it."""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from dawn_data.cli import app
from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.image import resize_cover, resized_intrinsics
from dawn_data.sources.drivingdojo import (
    DrivingDojoSource,
    clip_start_us,
    parse_action,
    parse_camera,
    parse_meta,
    read_action,
    reconstruct_poses,
)
from dawn_data.synth import drivingdojo_format as dojo
from dawn_data.synth import render
from dawn_data.synth.world import EGO_REAR_AXLE, simulate_log
from dawn_data.validate import validate
from dawn_data.windows import build_index

SEED, LOGS, SECONDS = 7, 2, 20.0
SIZE = (160, 90)  # W x H: the fleet's 16:9, small enough for tests
N = int(SECONDS * dojo.FPS)
OPTIONS = ConvertOptions(width=128, height=64)
PROPERTY = settings(max_examples=150, deadline=None)
finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dojo") / "raw"
    dojo.write(root, logs=LOGS, seconds=SECONDS, seed=SEED, image_size=SIZE)
    return root


@pytest.fixture(scope="module")
def converted(corpus, tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("dojo-ds") / "ds"
    summary = convert("drivingdojo", corpus, out, options=OPTIONS)
    return out, summary


@pytest.fixture(scope="module")
def sims() -> dict[str, object]:
    out = {}
    for i in range(LOGS):
        sim = simulate_log(SEED, i, SECONDS, dojo.FPS)
        out[dojo.clip_name(sim, SECONDS)] = sim
    return out


@pytest.fixture
def tiny(tmp_path) -> Path:
    """Two clips of 2 s (10 frames each) to break."""
    root = tmp_path / "tiny"
    dojo.write(root, logs=2, seconds=2.0, seed=1, image_size=SIZE)
    return root


def meta_of(root: Path) -> dict:
    return json.loads((root / "meta.json").read_text())


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def world_rear(sim) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) rear-axle positions and (N,) yaw of the world's ego, in the frame of its first pose."""
    yaw = np.unwrap(sim.ego[:, 3])
    rear = sim.ego[:, :2] - EGO_REAR_AXLE * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    d = rear - rear[0]
    c, s = math.cos(yaw[0]), math.sin(yaw[0])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1), yaw - yaw[0]


def pose_errors(xy: np.ndarray, yaw: np.ndarray, truth_xy: np.ndarray, truth_yaw: np.ndarray):
    """Max position error (m), the fitted start-heading rotation (rad), max yaw error (rad).

    A clip records relative motion only: its first heading is the direction of motion, which
    the world's recorded yaw leads by yaw_rate * dt / 2 (its Euler step). The rotation about the
    first pose that best fits the path is solved for, and bounded by the caller.
    """
    a = math.atan2(
        np.sum(xy[:, 0] * truth_xy[:, 1] - xy[:, 1] * truth_xy[:, 0]),
        np.sum(xy[:, 0] * truth_xy[:, 0] + xy[:, 1] * truth_xy[:, 1]),
    )
    c, s = math.cos(a), math.sin(a)
    fitted = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], -1)
    yaw_err = np.angle(np.exp(1j * (yaw + a - truth_yaw)))
    return float(np.hypot(*(fitted - truth_xy).T).max()), a, float(np.abs(yaw_err).max())


# ---------------------------------------------------------------------------------------------
# Writer


def test_writer_layout_and_fields(corpus, sims):
    meta = meta_of(corpus)
    assert sorted(meta) == sorted(sims) and len(meta) == LOGS
    for name, entry in meta.items():
        assert re.fullmatch(r"\d{6}_synth7-\d{3}_\d+\.0_\d+\.0", name)
        assert set(entry) == {"videos", "action_info"}
        assert entry["videos"] == [f"videos/{name}/{k:06d}.jpg" for k in range(N)]
        assert entry["action_info"] == [f"action_info/{name}/{k:06d}.txt" for k in range(N - 1)]
        assert sorted(p.name for p in (corpus / "videos" / name).iterdir()) == [
            f"{k:06d}.jpg" for k in range(N)
        ]
        assert len(list((corpus / "action_info" / name).iterdir())) == N - 1
        img = cv2.imread(str(corpus / entry["videos"][0]))
        assert img.shape == (SIZE[1], SIZE[0], 3)

        # one line "[dx dy dz]", no newline: what the official reader's line[1:-1].split() expects
        text = (corpus / entry["action_info"][0]).read_text()
        assert re.fullmatch(r"\[-?\d+\.\d{6} -?\d+\.\d{6} -?\d+\.\d{6}\]", text)
        dx, dy, dz = (float(v) for v in text[1:-1].split())
        # the camera's motion in its own frame: forward (z) by the distance the camera moved
        sim = sims[name]
        cam_world = sim.ego[:2, :2] + 1.0 * np.stack([np.cos(sim.ego[:2, 3]), np.sin(sim.ego[:2, 3])], -1)
        assert math.hypot(dx, dz) == pytest.approx(np.linalg.norm(cam_world[1] - cam_world[0]), abs=0.01)
        assert dz > 0.9 * math.hypot(dx, dz) and dy == 0.0  # flat ground, level camera

        info = json.loads((corpus / dojo.CAMERA_DIR / name / dojo.CAMERA_FILE).read_text())
        cam = render.front_camera(*SIZE, hfov_deg=dojo.HFOV_DEG)
        assert (info["width"], info["height"]) == SIZE
        np.testing.assert_allclose(info["intrinsic"], cam.intrinsics)
        ext = np.array(info["extrinsic"])
        np.testing.assert_allclose(ext[:3, 3], [1.0 + EGO_REAR_AXLE, 0.0, 1.5])  # rear-axle vehicle frame
        np.testing.assert_allclose(ext[:3, :3], cam.sensor2ego[:3, :3])
    # clip names carry the world's start time and the clip length
    for name, sim in sims.items():
        assert clip_start_us(name) == int(sim.t_us[0])
        assert name.endswith(f"_{sim.t_us[0] / 1e6 + SECONDS:.1f}")


def test_writer_is_deterministic_and_atomic(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    dojo.write(a, logs=1, seconds=1.0, seed=4, image_size=SIZE)
    dojo.write(b, logs=1, seconds=1.0, seed=4, image_size=SIZE)
    dojo.write(c, logs=1, seconds=1.0, seed=5, image_size=SIZE)
    assert tree_digest(a) == tree_digest(b) != tree_digest(c)
    dojo.write(a, logs=2, seconds=1.0, seed=4, image_size=SIZE)  # replaces the old corpus whole
    assert len(meta_of(a)) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]  # no temporary siblings left


# ---------------------------------------------------------------------------------------------
# Source -> unified dataset


def test_round_trip_convert_index_validate(corpus, converted, sims):
    out, summary = converted
    assert summary.logs == LOGS and not summary.skipped
    assert validate(out) == []
    ds = Dataset(out)
    assert sorted(ds.log_ids) == sorted(sims)
    logs = ds.logs
    assert logs["source"].to_list() == ["drivingdojo"] * LOGS and set(logs["split"]) == {"train"}
    K, _ = ds.camera(ds.log_ids[0])
    cam = render.front_camera(*SIZE, hfov_deg=dojo.HFOV_DEG)
    np.testing.assert_allclose(K, resized_intrinsics(cam.intrinsics, *SIZE, OPTIONS.width, OPTIONS.height))
    for log_id in ds.log_ids:
        frames = ds.frames(log_id=log_id).sort("frame_index")
        t = frames["timestamp_us"].to_numpy()
        # no timestamps in the files: frame k of the clip is START + k / 5 Hz
        k = (t - sims[log_id].t_us[0]) / 200_000
        assert np.all(k == np.round(k)) and k[0] == 0 and np.all(np.diff(k) > 0)
        assert frames["agents"].null_count() == len(frames)  # the corpus has no boxes: None, never []
        assert frames["driving_command"].null_count() == len(frames)
        assert frames["caption"].null_count() == len(frames)
        # dynamics are causal derivatives: the first frame has no past, nothing is invented for it
        for col in ("ego_vx", "ego_yaw_rate", "ego_ax"):
            assert frames[col].null_count() == 1 and frames[col][0] is None, col
        assert frames["source_token"].to_list() == [f"videos/{log_id}/{int(j):06d}.jpg" for j in k]
        # video frame j is the JPEG the frame came from
        picks = [0, len(frames) - 1]
        video = ds.read_video(log_id, picks)
        for got, j in zip(video, picks):
            jpg = cv2.cvtColor(cv2.imread(str(corpus / frames["source_token"][j])), cv2.COLOR_BGR2RGB)
            assert np.abs(got.astype(int) - resize_cover(jpg, OPTIONS.width, OPTIONS.height)).mean() < 4
    build_index(ds, history=4, future=12, stride=1)
    assert validate(out) == []


def test_round_trip_at_the_corpus_rate_divisor_keeps_every_other_frame(corpus, tmp_path):
    """At 2.5 Hz every other 5 Hz frame is an exact slot: no gaps, and every window is indexed."""
    out = tmp_path / "ds"
    summary = convert("drivingdojo", corpus, out, options=ConvertOptions(fps=2.5, width=128, height=64))
    assert summary.gaps == 0 and summary.frames == LOGS * N // 2
    ds = Dataset(out)
    build_index(ds, history=4, future=12, stride=1)
    assert ds.windows(4, 12, 1).height == LOGS * (N // 2 - 16 + 1)
    assert validate(out) == []


def test_converted_poses_within_5cm_of_the_world(corpus, converted, sims):
    out, _ = converted
    ds = Dataset(out)
    worst = 0.0
    for log_id in ds.log_ids:
        sim = sims[log_id]
        truth_xy, truth_yaw = world_rear(sim)
        frames = ds.frames(log_id=log_id).sort("frame_index")
        k = np.rint((frames["timestamp_us"].to_numpy() - sim.t_us[0]) / 200_000).astype(int)
        xy = np.stack([frames["ego_x"].to_numpy(), frames["ego_y"].to_numpy()], -1)
        err, rot, yaw_err = pose_errors(xy, frames["ego_yaw"].to_numpy(), truth_xy[k], truth_yaw[k])
        assert k[-1] >= N - 5 and np.hypot(*truth_xy[-1]) > 50  # the whole 20 s, a real distance
        assert err < 0.05, (log_id, err)
        assert abs(rot) < 2e-3 and yaw_err < 3e-3, (log_id, rot, yaw_err)
        worst = max(worst, err)
        # every 5 Hz frame of the source too, and its ego-frame velocity against the world's
        rec = DrivingDojoSource(corpus).read_log(log_id)
        fr = list(rec.frames)
        xy5 = np.array([[f.ego_x, f.ego_y] for f in fr])
        err5, _, _ = pose_errors(xy5, np.array([f.ego_yaw for f in fr]), truth_xy, truth_yaw)
        assert err5 < 0.05
        vx = np.array([f.ego_vx for f in fr])  # the rear axle's forward speed is the box's
        assert np.abs(vx[2:] - sim.ego[2:, 4]).max() < 0.15  # causal derivatives of 5 Hz poses
        assert all(f.ego_z == 0.0 for f in fr)
    print(f"max converted pose error over {LOGS} clips of {SECONDS:g} s: {worst * 100:.2f} cm")


# ---------------------------------------------------------------------------------------------
# Reconstruction on exactly known drives


def rear_poses(heading, distances: np.ndarray, substeps: int = 400) -> np.ndarray:
    """(N, 3) x, y, yaw of a no-slip rear axle driving forwards with yaw heading(arc length).

    `distances` (N - 1,) are the arc lengths of the steps; positions by Simpson's rule.
    """
    sigma = np.concatenate([[0.0], np.cumsum(distances)])
    w = np.ones(2 * substeps + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    poses = [(0.0, 0.0, float(heading(0.0)))]
    for k in range(len(distances)):
        s = np.linspace(sigma[k], sigma[k + 1], 2 * substeps + 1)
        h = (s[1] - s[0]) / 3.0
        x, y, _ = poses[-1]
        poses.append((x + h * w @ np.cos(heading(s)), y + h * w @ np.sin(heading(s)), float(heading(s[-1]))))
    return np.array(poses)


def clothoid(k0: float, k1: float):
    """Heading of curvature k0 + k1 * arc length."""
    return lambda s: k0 * s + k1 * np.square(s) / 2


def camera_steps(poses: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """(N - 1, 3) camera displacements in the vehicle frame of each step's start."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    cam = poses[:, :2] + np.stack([c * lever[0] - s * lever[1], s * lever[0] + c * lever[1]], -1)
    d = np.diff(cam, axis=0)
    return np.stack(
        [c[:-1] * d[:, 0] + s[:-1] * d[:, 1], -s[:-1] * d[:, 0] + c[:-1] * d[:, 1], 0 * d[:, 0]], -1
    )


LEVER = np.array([2.35, 0.3, 1.5])


@pytest.mark.parametrize(
    "heading, distances, tol",
    [
        (clothoid(1 / 40.0, 0.0), np.full(60, 3.0), 1e-9),  # circle: the arc model alone is exact
        (clothoid(-1 / 25.0, 0.0), np.linspace(3.0, 0.4, 50), 1e-9),  # braking through a tight bend
        # Curvature changing along the path: a circular arc per step would be 26-39 cm off here. The
        # heading cubic uses no translation after a step (causality), so the first step, with only
        # its own chord, is a circular arc: that misses a clothoid's chord angle by k1 s^2 / 12 and
        # turns the rest of the path by it (8.5 mm after 150 m into a 30 m radius); an S-bend is
        # 8.6 mm off after 210 m (5 mm with the cubic centred on each step, which looked ahead).
        (clothoid(0.0, 1 / 30.0 / 150.0), np.full(60, 2.5), 1e-2),  # straight into a 30 m radius
        (clothoid(0.01, -2e-4), np.abs(np.sin(np.arange(80) / 9.0)) * 3 + 0.2, 2e-5),  # and speed varies
        (lambda s: 0.6 * np.sin(s / 25.0), np.full(70, 3.0), 1e-2),  # S-bends, 42 m radius at the apexes
    ],
)
def test_reconstruction_of_known_drives(heading, distances, tol):
    truth = rear_poses(heading, distances)
    truth[:, 2] -= truth[0, 2]  # the clip frame: first heading 0 (the sine starts at 0 anyway)
    got = reconstruct_poses(camera_steps(truth, LEVER), LEVER)
    assert np.hypot(*(got[:, :2] - truth[:, :2]).T).max() < tol
    assert np.abs(got[:, 3] - truth[:, 2]).max() < tol / 20


def test_vehicle_origin_ahead_of_the_rear_axle():
    """With rear_axle_x the ego pose is the vehicle-frame origin, the turn still solved at the axle."""
    truth = rear_poses(clothoid(1 / 30.0, 0.0), np.full(40, 2.0))
    axle_x = -1.35  # rear axle 1.35 m behind the origin (a box-centre vehicle frame)
    lever_from_origin = LEVER + [axle_x, 0.0, 0.0]
    got = reconstruct_poses(camera_steps(truth, LEVER), lever_from_origin, rear_axle_x=axle_x)
    origin = truth[:, :2] + 1.35 * np.stack([np.cos(truth[:, 2]), np.sin(truth[:, 2])], -1)
    assert np.hypot(*(got[:, :2] - (origin - origin[0])).T).max() < 1e-6


def test_standstill_keeps_the_heading_and_reversing_is_backwards():
    distances = np.concatenate([np.full(20, 2.0), np.zeros(10), np.full(20, 2.0)])
    truth = rear_poses(clothoid(1 / 50.0, 0.0), distances)
    got = reconstruct_poses(camera_steps(truth, LEVER), LEVER)
    assert np.all(got[20:31, 3] == got[20, 3]) and np.all(got[20:31, :2] == got[20, :2])
    assert np.hypot(*(got[:, :2] - truth[:, :2]).T).max() < 1e-6
    # the same arc driven backwards: poses in reverse order, the heading unchanged
    fwd = rear_poses(clothoid(1 / 50.0, 0.0), np.full(30, 1.0))[::-1].copy()
    fwd[:, :2] -= fwd[0, :2]
    c, s = math.cos(-fwd[0, 2]), math.sin(-fwd[0, 2])
    fwd[:, :2] = fwd[:, :2] @ np.array([[c, s], [-s, c]])
    fwd[:, 2] -= fwd[0, 2]
    got = reconstruct_poses(camera_steps(fwd, LEVER), LEVER)
    assert np.hypot(*(got[:, :2] - fwd[:, :2]).T).max() < 1e-6
    assert np.abs(got[:, 3] - fwd[:, 2]).max() < 1e-8


def test_noise_while_stopped_cannot_spin_the_heading():
    rng = np.random.default_rng(0)
    steps = np.zeros((40, 3))
    steps[:, :2] = rng.normal(0, 1e-3, (40, 2))  # millimetre jitter of a localisation at a standstill
    got = reconstruct_poses(steps, LEVER, max_curvature=0.25)
    travelled = np.hypot(steps[:, 0], steps[:, 1]).sum()
    assert np.abs(np.diff(got[:, 3])).sum() <= 0.25 * travelled * 1.1
    assert np.hypot(*got[-1, :2]) < 0.05


@PROPERTY
@given(
    st.lists(st.tuples(finite, finite, finite).map(lambda t: np.array(t) / 1e3), max_size=30),
    st.tuples(finite, finite, finite).map(lambda t: np.array(t) / 2e3),
    st.floats(-2.0, 2.0),
)
def test_reconstruction_of_any_steps_is_finite_and_turns_within_the_curvature_bound(steps, lever, axle_x):
    steps = np.array(steps).reshape(-1, 3)  # up to 10 m per step in any direction
    got = reconstruct_poses(steps, lever, rear_axle_x=axle_x, max_curvature=0.25)
    assert got.shape == (len(steps) + 1, 4) and np.all(np.isfinite(got))
    assert np.all(got[0] == 0.0)
    chord = np.hypot(steps[:, 0], steps[:, 1])
    assert np.all(np.abs(np.diff(got[:, 3])) <= 0.25 * chord / 0.5 + 1e-9)


# ---------------------------------------------------------------------------------------------
# Bad input


def test_missing_action_file_skips_that_clip(tiny, tmp_path):
    meta = meta_of(tiny)
    broken, kept = sorted(meta)
    missing = tiny / meta[broken]["action_info"][4]
    missing.unlink()
    with pytest.raises(SkipLog) as e:
        DrivingDojoSource(tiny).read_log(broken)
    assert str(missing) in e.value.reason
    summary = convert("drivingdojo", tiny, tmp_path / "ds", options=OPTIONS)
    assert summary.logs == 1 and str(missing) in summary.skipped[broken]
    assert Dataset(tmp_path / "ds").log_ids == [kept]


def test_clip_not_downloaded_or_without_motion_is_skipped(tiny):
    meta = meta_of(tiny)
    a, b = sorted(meta)
    shutil.rmtree(tiny / "videos" / a)
    meta[b]["action_info"] = []
    (tiny / "meta.json").write_text(json.dumps(meta))
    src = DrivingDojoSource(tiny)
    with pytest.raises(SkipLog, match="not present"):
        src.read_log(a)
    with pytest.raises(SkipLog, match="no action files"):
        src.read_log(b)


@pytest.mark.parametrize("text", ["[1.0 2.0]", "1.0 2.0 3.0", "[a b c]", "", "[1 2 3 4]", "[1.0 2.0 nan]"])
def test_unparsable_action_line_names_the_file(tiny, tmp_path, text):
    meta = meta_of(tiny)
    bad = tiny / meta[sorted(meta)[0]]["action_info"][2]
    bad.write_text(text + "\n0 0 0\n")
    with pytest.raises(DawnDataError) as e:
        DrivingDojoSource(tiny).read_log(sorted(meta)[0])
    assert e.value.path == str(bad)
    with pytest.raises(DawnDataError) as e:
        convert("drivingdojo", tiny, tmp_path / "ds", options=OPTIONS)
    assert e.value.path == str(bad)
    assert not (tmp_path / "ds").exists()


def test_meta_listing_a_missing_frame_names_it(tiny):
    meta = meta_of(tiny)
    clip = sorted(meta)[1]
    meta[clip]["videos"][3] = f"videos/{clip}/999999.jpg"
    (tiny / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DawnDataError) as e:
        DrivingDojoSource(tiny).read_log(clip)
    assert e.value.path == str(tiny / "videos" / clip / "999999.jpg")


def test_wrong_number_of_action_files_names_meta(tiny):
    meta = meta_of(tiny)
    clip = sorted(meta)[0]
    meta[clip]["action_info"].pop()
    (tiny / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DawnDataError, match="9 expected") as e:
        DrivingDojoSource(tiny).read_log(clip)
    assert e.value.path == str(tiny / "meta.json")


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_corrupt_jpeg_names_the_file(tiny, tmp_path, damage):
    meta = meta_of(tiny)
    clip = sorted(meta)[0]
    bad = tiny / meta[clip]["videos"][0]  # the first frame: kept at any dataset rate
    data = bad.read_bytes()
    bad.write_bytes(
        data[: len(data) // 2] if damage == "truncate" else b"\xff\xd8" + b"\x17" * 500 + b"\xff\xd9"
    )
    rec = DrivingDojoSource(tiny).read_log(clip)  # pixels are loaded lazily
    frames = list(rec.frames)
    assert frames[1].image().shape == (SIZE[1], SIZE[0], 3)
    with pytest.raises(DawnDataError) as e:
        frames[0].image()
    assert e.value.path == str(bad)
    with pytest.raises(DawnDataError) as e:
        convert("drivingdojo", tiny, tmp_path / "ds", options=OPTIONS)
    assert e.value.path == str(bad)


def test_bad_meta_and_camera_files(tiny):
    meta_path = tiny / "meta.json"
    original = meta_path.read_text()
    for content in ("{not json", "[1, 2]", '{"clip": {"videos": "a.jpg", "action_info": []}}'):
        meta_path.write_text(content)
        with pytest.raises(DawnDataError) as e:
            DrivingDojoSource(tiny).list_logs()
        assert e.value.path == str(meta_path)
    meta_path.unlink()
    with pytest.raises(DawnDataError, match="missing"):
        DrivingDojoSource(tiny).list_logs()
    meta_path.write_text(original)
    clip = sorted(json.loads(original))[0]
    cam_file = tiny / dojo.CAMERA_DIR / clip / dojo.CAMERA_FILE
    cam_file.write_text('{"intrinsic": [[1, 0], [0, 1]], "extrinsic": []}')
    with pytest.raises(DawnDataError) as e:
        DrivingDojoSource(tiny).read_log(clip)
    assert e.value.path == str(cam_file)
    # without camera information: a nominal 120-degree pinhole at the vehicle origin
    shutil.rmtree(cam_file.parent)
    rec = DrivingDojoSource(tiny).read_log(clip)
    assert (rec.camera.width, rec.camera.height) == SIZE
    assert rec.camera.intrinsics[0, 0] == pytest.approx(SIZE[0] / 2 / math.tan(math.radians(60)))


def test_options_arrive_as_strings(tiny):
    clip = sorted(meta_of(tiny))[0]
    rec = DrivingDojoSource(tiny, fps="10", rear_axle_x="0", max_curvature="0.2").read_log(clip)
    t = np.array([f.timestamp_us for f in rec.frames])
    assert np.all(np.diff(t) == 100_000) and t[0] == clip_start_us(clip)
    with pytest.raises(DawnDataError, match="fps"):
        DrivingDojoSource(tiny, fps="fast")
    with pytest.raises(DawnDataError, match="fps"):
        DrivingDojoSource(tiny, fps="0")
    with pytest.raises(DawnDataError, match="unknown drivingdojo option"):
        DrivingDojoSource(tiny, fsp="5")


def test_command_line_synth_and_convert(tmp_path):
    runner = CliRunner()
    raw, out = tmp_path / "raw", tmp_path / "ds"
    res = runner.invoke(app, ["synth", "drivingdojo", "--out", str(raw), "--logs", "1", "--seconds", "2"])
    assert res.exit_code == 0, res.output
    args = ["convert", "drivingdojo", "--src", str(raw), "--out", str(out), "--size", "128x64"]
    res = runner.invoke(app, [*args, "-O", "fps=5", "-O", "rear-axle-x=0"])
    assert res.exit_code == 0, res.output
    assert validate(out) == []
    res = runner.invoke(app, [*args, "--overwrite", "-O", "fps=abc"])
    assert res.exit_code == 1 and "fps" in res.output


# ---------------------------------------------------------------------------------------------
# Properties of the record parsers


@PROPERTY
@given(st.tuples(finite, finite, finite))
def test_action_line_round_trip(t):
    got = parse_action(dojo.format_action(t))
    np.testing.assert_allclose(got, t, atol=5e-7, rtol=0)


@PROPERTY
@given(
    st.tuples(finite, finite, finite),
    st.sampled_from([" ", "  ", ", ", ",", "\t"]),
    st.sampled_from(["", "\n", "\n[9 9 9]\nmore lines", "  \r\n"]),
)
def test_action_line_accepts_numpy_style_spacing(t, sep, tail):
    text = "[ " + sep.join(repr(v) for v in t) + " ]" + tail
    assert parse_action(text) == t


@PROPERTY
@given(st.text(max_size=40))
def test_malformed_action_lines_raise_dawn_data_error(text):
    try:
        got = parse_action(text, "x.txt")
    except DawnDataError as e:
        assert e.path == "x.txt"
        return
    assert len(got) == 3 and all(math.isfinite(v) for v in got)
    assert text.split("\n", 1)[0].strip().startswith("[")


@PROPERTY
@given(
    st.lists(finite, min_size=0, max_size=6).filter(lambda v: len(v) != 3),
    st.sampled_from(["[{}]", "{}", "[{}", "({})"]),
)
def test_wrong_number_of_values_is_rejected(values, shape):
    with pytest.raises(DawnDataError):
        parse_action(shape.format(" ".join(map(str, values))))


@PROPERTY
@given(st.binary(max_size=60))
def test_action_file_bytes_never_raise_anything_else(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("act") / "a.txt"
    path.write_bytes(data)
    try:
        got = read_action(path)
    except DawnDataError as e:
        assert e.path == str(path)
    else:
        assert len(got) == 3


segment = st.text(alphabet="abcXYZ019_-.", min_size=1, max_size=8).filter(lambda s: s not in (".", ".."))
rel_path = st.lists(segment, min_size=1, max_size=3).map("/".join)


@PROPERTY
@given(
    st.dictionaries(
        segment, st.tuples(st.lists(rel_path, max_size=4), st.lists(rel_path, max_size=3)), max_size=4
    )
)
def test_meta_round_trip(clips):
    data = {name: {"videos": v, "action_info": a} for name, (v, a) in clips.items()}
    got = parse_meta(json.loads(json.dumps(data)), Path("meta.json"))
    assert sorted(got) == sorted(clips)
    for name, (v, a) in clips.items():
        assert got[name].frames == v and got[name].actions == a


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=12,
)


@PROPERTY
@given(
    st.one_of(
        json_values,
        st.dictionaries(st.text(max_size=5), json_values, max_size=3),
        st.dictionaries(segment, st.fixed_dictionaries({"videos": json_values, "action_info": json_values})),
    )
)
def test_malformed_meta_raises_dawn_data_error(data):
    try:
        got = parse_meta(data, Path("meta.json"))
    except DawnDataError as e:
        assert e.path == "meta.json"
        return
    for clip in got.values():
        assert all(isinstance(p, str) and p for p in clip.frames + clip.actions)


@PROPERTY
@given(st.sampled_from(["/abs/x.jpg", "../x.jpg", "videos/../../x.jpg", "", 3, None]))
def test_meta_paths_must_stay_inside_the_root(bad):
    with pytest.raises(DawnDataError):
        parse_meta({"c": {"videos": ["videos/c/0.jpg", bad], "action_info": []}}, Path("meta.json"))


@PROPERTY
@given(json_values | st.fixed_dictionaries({"intrinsic": json_values, "extrinsic": json_values}))
def test_malformed_camera_files_raise_dawn_data_error(data):
    try:
        parse_camera(data, Path("camera.json"))
    except DawnDataError as e:
        assert e.path == "camera.json"


@PROPERTY
@given(
    st.text(alphabet="0123456789_-abs", max_size=14),
    st.integers(0, 2_000_000_000),
    st.integers(0, 3600),
    st.integers(0, 9),
)
def test_clip_start_time_round_trip(prefix, start, length, tenth):
    name = f"{prefix}_{start}.{tenth}_{start + length + 1}.0"
    assert clip_start_us(name) == start * 1_000_000 + tenth * 100_000
    assert clip_start_us(f"{prefix}_clip") is None
