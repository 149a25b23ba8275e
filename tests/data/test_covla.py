"""CoVLA: the synthetic corpus in the release's on-disk format, and the reader that converts it."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import av
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from dawn_data.convert import ConvertOptions, convert
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError, SkipLog
from dawn_data.geometry import to_ego_frame
from dawn_data.image import resize_cover
from dawn_data.resample import resample_indices
from dawn_data.sources.covla import (
    CovlaSource,
    SequentialFrames,
    _array,
    iter_json_records,
    parse_caption,
    parse_state,
    read_states,
)
from dawn_data.synth import covla_format, render
from dawn_data.synth.world import EGO_REAR_AXLE, EGO_WHEELBASE, simulate_log
from dawn_data.validate import validate
from dawn_data.windows import build_index, windows_for_log

SEED, LOGS, SECONDS = 3, 2, 20.0
SIZE = (160, 100)  # W x H: the real 1928x1208 aspect, small enough for tests
N = int(SECONDS * covla_format.FPS)
STATE_FIELDS = (
    "vEgo", "vEgoRaw", "aEgo", "steeringAngleDeg", "steeringTorque", "brake", "brakePressed", "gas",
    "gasPressed", "gearShifter", "leftBlinker", "rightBlinker", "orientations_calib", "orientations_ecef",
    "orientations_ned", "positions_ecef", "velocities_calib", "velocities_ecef", "accelerations_calib",
    "accelerations_device", "angular_velocities_calib", "angular_velocities_device", "timestamp",
)  # fmt: skip
CAPTION_FIELDS = (
    "plain_caption", "rich_caption", "risk", "risk_correct", "risk_yes_rate", "weather", "weather_rate",
    "road", "road_rate", "is_tunnel", "is_tunnel_yes_rate", "is_highway", "is_highway_yes_rate",
    "has_pedestrian", "has_pedestrian_yes_rate", "has_carrier_car",
)  # fmt: skip


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("covla") / "corpus"
    covla_format.write(root, logs=LOGS, seconds=SECONDS, seed=SEED, image_size=SIZE)
    return root


@pytest.fixture(scope="module")
def sims():
    return [simulate_log(SEED, i, seconds=SECONDS, hz=covla_format.FPS) for i in range(LOGS)]


@pytest.fixture(scope="module")
def dataset(corpus, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("covla-ds") / "ds"
    summary = convert("covla", corpus, out, options=ConvertOptions(width=256, height=128))
    assert summary.logs == LOGS and summary.skipped == {}
    return out


def _kept(sim) -> np.ndarray:
    """Source frames the converter keeps at 2 Hz (its own resampling rule)."""
    return np.array(resample_indices(sim.t_us, 2.0).indices)


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _scenes(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "states").glob("*.jsonl"))


# ---------------------------------------------------------------------------------------------
# Writer


def test_writer_files_are_the_release_layout_with_its_fields(corpus, sims):
    scenes = _scenes(corpus)
    assert len(scenes) == LOGS and scenes == [covla_format.scene_name(s) for s in sims]
    assert scenes[0].startswith("2018-06-26--") and scenes[0].endswith("--0_first")
    for i, scene in enumerate(scenes):
        sim = sims[i]
        with av.open(str(corpus / "videos" / f"{scene}.mp4")) as c:
            s = c.streams.video[0]
            assert s.codec_context.name == "hevc" and float(s.average_rate) == 20.0
            assert (s.codec_context.width, s.codec_context.height) == SIZE and s.frames == N

        raw = _lines(corpus / "states" / f"{scene}.jsonl")
        assert len(raw) == N
        wrapped = i % 2 == 1  # even scenes: Mini shape, odd: full-release shape
        for k in (0, 137, N - 1):
            if wrapped:
                assert list(raw[k]) == [str(k)] and "ego_state" not in raw[k][str(k)]
                rec, ego = raw[k][str(k)], raw[k][str(k)]
            else:
                assert raw[k]["frame_id"] == k
                rec, ego = raw[k], raw[k]["ego_state"]
            assert set(STATE_FIELDS) <= set(ego)
            assert ego["timestamp"] == sim.t_us[k] // 1000  # Unix ms
            assert ego["vEgo"] == pytest.approx(sim.ego[k, 4], abs=1e-6)
            assert ego["velocities_calib"][1] == pytest.approx(-sim.ego[k, 5], abs=1e-6)  # y right
            assert ego["angular_velocities_calib"][2] == pytest.approx(-sim.ego[k, 8], abs=1e-6)  # z down
            assert ego["gearShifter"] == "drive" and ego["leftBlinker"] is False
            # 60 future positions (3 s) in the ego frame at k, the current one first
            traj = np.array(rec["trajectory"])
            assert rec["trajectory_count"] == len(traj) == min(60, N - k) and traj.shape[1] == 3
            np.testing.assert_allclose(traj[0], 0.0, atol=1e-6)
            j = k + len(traj) - 1
            fx, fy = to_ego_frame(sim.ego[j, 0], sim.ego[j, 1], *sim.ego[k, [0, 1, 3]])
            np.testing.assert_allclose(traj[-1, :2], [fx, fy], atol=1e-5)
            K, E = np.array(rec["intrinsic_matrix"]), np.array(rec["extrinsic_matrix"])
            # the real camera (fx 2648 px at 1928 px wide), scaled to the written size
            np.testing.assert_allclose(K, [[2648 * 160 / 1928, 0, 80], [0, 2648 * 160 / 1928, 50], [0, 0, 1]])
            # extrinsic maps ego -> camera: a point 20 m ahead at camera height projects to the centre
            uvw = K @ (E @ [21.0, 0.0, 1.5, 1.0])[:3]
            np.testing.assert_allclose(uvw[:2] / uvw[2], [80, 50], atol=1e-6)

        # steering wheel agrees in sign with the yaw rate wherever the ego is moving and turning
        steer = np.array(
            [(r[str(k)] if wrapped else r["ego_state"])["steeringAngleDeg"] for k, r in enumerate(raw)]
        )
        turning = (sim.ego[:, 4] > 1.0) & (np.abs(sim.ego[:, 8]) > 0.02)
        assert turning.any() and np.all(np.sign(steer[turning]) == np.sign(sim.ego[turning, 8]))


def test_captions_describe_the_world(corpus, sims):
    for i, scene in enumerate(_scenes(corpus)):
        raw = _lines(corpus / "captions" / f"{scene}.jsonl")
        assert len(raw) == N
        recs = [r[str(k)] for k, r in enumerate(raw)] if i % 2 else raw
        seen_lead = False
        for k in range(0, N, 7):
            cap, facts = recs[k], sims[i].facts_at(k)
            assert set(CAPTION_FIELDS) <= set(cap)
            plain = cap["plain_caption"]
            assert plain.startswith("The ego vehicle is ") and cap["rich_caption"].startswith(plain)
            assert cap["risk"] in cap["rich_caption"] and cap["weather"] == "sunny"
            if facts["speed_mps"] >= 0.5:
                assert f"({round(facts['speed_mps'])} m/s)" in plain
            else:
                assert "stopped" in plain
            if facts["lead_gap_m"] is None:
                assert "following" not in plain
            else:
                seen_lead = True
                assert (
                    f"following a {facts['lead_category'].split('.')[1]} {max(facts['lead_gap_m'], 0):.0f} m"
                    in plain
                )
                assert ("which is braking" in plain) == facts["lead_braking"]
            if facts["bend_radius_m"] is None:
                assert "straight road" in plain
            else:
                side = "left" if facts["bend_radius_m"] > 0 else "right"
                assert re.search(rf"curving (sharply )?{side}|{side} bend \d+ m ahead", plain), plain
        assert seen_lead


def test_writer_is_deterministic_and_atomic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    covla_format.write(a, logs=2, seconds=1.0, seed=11, image_size=SIZE)
    covla_format.write(b, logs=2, seconds=1.0, seed=11, image_size=SIZE)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 6
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    covla_format.write(a, logs=1, seconds=1.0, seed=12, image_size=SIZE)  # replaces the previous corpus
    assert len(list((a / "videos").iterdir())) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # no temporary folders left


# ---------------------------------------------------------------------------------------------
# Reader: round trip through the converter


def test_synth_convert_index_validate_round_trip(corpus, sims, dataset):
    ds = Dataset(dataset)
    assert validate(dataset) == []
    build_index(ds, history=4, future=12, stride=1)
    assert validate(dataset) == []
    windows = ds.windows(4, 12, 1)
    # the core's resampling and windowing of the source timestamps, nothing lost or added on the way
    per_log = windows.group_by("log_id").len().sort("log_id")["len"].to_list()
    expect = [len(windows_for_log(sim.t_us[_kept(sim)], 2.0, 4, 12, 1)) for sim in sims]
    assert per_log == expect and min(expect) >= 20
    for i, scene in enumerate(_scenes(corpus)):
        frames = ds.frames(log_id=scene).sort("frame_index")
        src = _kept(sims[i])  # 20 fps -> 2 Hz: every 10th source frame
        assert len(frames) == len(src) and 40 <= len(src) <= 41 and np.isin(np.diff(src), (9, 10)).all()
        assert frames["timestamp_us"].to_list() == sims[i].t_us[src].tolist()
        assert frames["source_token"].to_list() == [f"{scene}/{j}" for j in src]
        raw = _lines(corpus / "captions" / f"{scene}.jsonl")
        plain = [(r[str(j)] if i % 2 else r)["plain_caption"] for j, r in enumerate(raw)]
        assert frames["caption"].to_list() == [plain[j] for j in src]
        assert frames["agents"].null_count() == len(frames)  # CoVLA has no boxes
        assert set(frames["driving_command"].to_list()) == {1}  # blinkers off: follow the road
        np.testing.assert_allclose(frames["ego_vx"].to_numpy(), sims[i].ego[src, 4], atol=1e-5)
        np.testing.assert_allclose(frames["ego_yaw_rate"].to_numpy(), sims[i].ego[src, 8], atol=1e-5)
        log = ds.log(scene)
        road = "wide road" if sims[i].road.lane_width >= 3.5 else "narrow road"
        assert log["description"] == f"sunny, {road}" and log["date"] == "2018-06-26"
        assert log["split"] == "train" and log["source"] == "covla"
    K, sensor2ego = ds.camera(_scenes(corpus)[0])
    cam = covla_format.covla_camera(*SIZE)
    np.testing.assert_allclose(sensor2ego, cam.sensor2ego, atol=1e-8)
    np.testing.assert_allclose(K[0, 0], cam.intrinsics[0, 0] * 256 / 160)


def test_converted_video_frames_are_the_rendered_ones(corpus, sims, dataset):
    ds = Dataset(dataset)
    scene = _scenes(corpus)[1]
    cam = covla_format.covla_camera(*SIZE)
    got = ds.read_video(scene, [0, 17, 33])
    for img, j in zip(got, [0, 17, 33]):
        right = resize_cover(render.render(sims[1], 10 * j, cam), 256, 128).astype(int)
        wrong = resize_cover(render.render(sims[1], (10 * j + 100) % N, cam), 256, 128).astype(int)
        assert np.abs(img.astype(int) - right).mean() < 0.5 * np.abs(img.astype(int) - wrong).mean()


def _pose_errors(frames, sim, src, rear_axle: bool = False) -> tuple[float, float]:
    """Max position (m) and heading (rad) error of reconstructed poses against the world's, both
    expressed relative to the first frame (the reconstruction's origin)."""
    x, y = np.array([f.ego_x for f in frames]), np.array([f.ego_y for f in frames])
    yaw = np.unwrap([f.ego_yaw for f in frames])
    gx, gy, gyaw = sim.ego[src, 0], sim.ego[src, 1], np.unwrap(sim.ego[src, 3])
    if rear_axle:
        gx, gy = gx - EGO_REAR_AXLE * np.cos(gyaw), gy - EGO_REAR_AXLE * np.sin(gyaw)
    lx, ly = to_ego_frame(gx, gy, gx[0], gy[0], gyaw[0])
    rx, ry = to_ego_frame(x, y, x[0], y[0], yaw[0])
    return float(np.hypot(lx - rx, ly - ry).max()), float(np.abs((yaw - yaw[0]) - (gyaw - gyaw[0])).max())


def test_converted_poses_within_5cm_of_the_world_over_20s(corpus, sims, dataset):
    ds = Dataset(dataset)
    for i, scene in enumerate(_scenes(corpus)):
        f = ds.frames(log_id=scene).sort("frame_index")
        src = _kept(sims[i])
        x, y, yaw = f["ego_x"].to_numpy(), f["ego_y"].to_numpy(), np.unwrap(f["ego_yaw"].to_numpy())
        sim = sims[i]
        # local frame: origin at the first pose, x east / y north (the writer's world x / y)
        gx, gy = sim.ego[src, 0] - sim.ego[0, 0], sim.ego[src, 1] - sim.ego[0, 1]
        err = np.hypot(x - gx, y - gy)
        yaw_err = np.abs(np.angle(np.exp(1j * (yaw - sim.ego[src, 3]))))
        path = np.hypot(np.diff(gx), np.diff(gy)).sum()
        print(f"{scene}: {path:.0f} m in {SECONDS:.0f} s, max pose error {err.max() * 100:.3f} cm, "
              f"max yaw error {yaw_err.max():.2e} rad")  # fmt: skip
        assert path > 50.0 and err.max() < 0.05 and yaw_err.max() < 1e-3


@pytest.mark.parametrize(
    "options, tol_m, rear_axle",
    [
        ({"yaw": "yaw_rate"}, 0.05, False),  # heading integrated from the calibrated yaw rate
        ({"pose": "ecef"}, 0.05, False),  # positions_ecef on the tangent plane
        # vEgo + steering through the bicycle model: the path of the rear axle (no lateral slip there)
        ({"yaw": "steering", "wheelbase": str(EGO_WHEELBASE), "steer_ratio": "15"}, 0.25, True),
    ],
)
def test_other_heading_sources_reconstruct_the_path(corpus, sims, options, tol_m, rear_axle):
    source = CovlaSource(corpus, **options)
    for i, scene in enumerate(source.list_logs()):
        frames = source.read_log(scene).frames[::10]
        err, yaw_err = _pose_errors(frames, sims[i], np.arange(0, N, 10), rear_axle)
        print(f"{options}: {scene} max pose error {err * 100:.2f} cm, yaw {yaw_err:.1e} rad")
        assert err < tol_m and yaw_err < 2e-3


def test_video_is_decoded_forward_one_frame_at_a_time(corpus, sims):
    scene = _scenes(corpus)[0]
    path = corpus / "videos" / f"{scene}.mp4"
    video = SequentialFrames(path, N)
    cam = covla_format.covla_camera(*SIZE)
    a = video.frame(5)
    b = video.frame(40)
    assert video._next == 41  # moved forward, nothing decoded beyond the frame asked for
    again = video.frame(5)  # going back restarts the decoder
    np.testing.assert_array_equal(a, again)
    for img, k in ((a, 5), (b, 40)):
        assert img.shape == (SIZE[1], SIZE[0], 3)
        right = np.abs(img.astype(int) - render.render(sims[0], k, cam)).mean()
        wrong = np.abs(img.astype(int) - render.render(sims[0], k + 40, cam)).mean()
        assert right < 0.5 * wrong
    video.frame(N - 1)
    assert video._container is None  # closed after the last frame
    with pytest.raises(DawnDataError, match="ends after"):
        SequentialFrames(path, N + 5).frame(N + 2)


# ---------------------------------------------------------------------------------------------
# Bad input


@pytest.fixture
def small(tmp_path) -> Path:
    root = tmp_path / "small"
    covla_format.write(root, logs=2, seconds=2.0, seed=5, image_size=SIZE)
    return root


def _rewrite(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def test_malformed_jsonl_line_names_file_and_line(small, tmp_path):
    states = small / "states" / f"{_scenes(small)[1]}.jsonl"
    _rewrite(states, lambda ls: ls[:6] + [ls[6][: len(ls[6]) // 2]] + ls[7:])
    with pytest.raises(DawnDataError) as e:
        convert("covla", small, tmp_path / "ds", options=ConvertOptions(width=64, height=32))
    assert e.value.path == str(states) and e.value.problem.startswith("line 7: not valid JSON")
    assert not (tmp_path / "ds").exists()

    captions = small / "captions" / f"{_scenes(small)[0]}.jsonl"
    _rewrite(captions, lambda ls: ls[:2] + ['{"plain_caption": 3}'] + ls[3:])
    with pytest.raises(DawnDataError) as e:
        CovlaSource(small).read_log(_scenes(small)[0])
    assert e.value.path == str(captions) and "line 3: plain_caption must be a string" in e.value.problem


def test_zero_length_or_missing_video_skips_the_scene(small, tmp_path):
    first, second = _scenes(small)
    (small / "videos" / f"{first}.mp4").write_bytes(b"")
    summary = convert("covla", small, tmp_path / "ds", options=ConvertOptions(width=64, height=32))
    assert summary.logs == 1 and summary.skipped == {first: f"video videos/{first}.mp4 is empty (0 bytes)"}
    assert Dataset(tmp_path / "ds").log_ids == [second] and validate(tmp_path / "ds") == []
    (small / "videos" / f"{second}.mp4").unlink()
    with pytest.raises(SkipLog, match="no video"):
        CovlaSource(small).read_log(second)
    (small / "videos" / f"{first}.mp4").write_bytes(b"not an mp4 at all")
    with pytest.raises(DawnDataError, match="cannot open video") as e:
        CovlaSource(small).read_log(first)
    assert e.value.path.endswith(f"{first}.mp4")


def test_states_with_fewer_records_than_frames(small):
    scene = _scenes(small)[0]
    states = small / "states" / f"{scene}.jsonl"
    _rewrite(states, lambda ls: ls[:-3])
    with pytest.raises(DawnDataError) as e:
        CovlaSource(small).read_log(scene)
    assert (
        e.value.path == str(states)
        and e.value.problem == f"has 37 state records but {scene}.mp4 has 40 frames"
    )


@pytest.mark.parametrize("scene_index", [0, 1])  # both record shapes
def test_duplicated_timestamps_name_the_states_file(small, scene_index, tmp_path):
    scene = _scenes(small)[scene_index]
    states = small / "states" / f"{scene}.jsonl"

    def repeat(ls):
        recs = [json.loads(line) for line in ls]
        body = lambda r: r[next(iter(r))] if scene_index else r["ego_state"]  # noqa: E731
        body(recs[12])["timestamp"] = body(recs[11])["timestamp"]
        return [json.dumps(r) for r in recs]

    _rewrite(states, repeat)
    with pytest.raises(DawnDataError) as e:
        convert("covla", small, tmp_path / "ds", options=ConvertOptions(width=64, height=32))
    assert (
        e.value.path == str(states)
        and e.value.problem.startswith("line 13: timestamp")
        and "repeats" in str(e.value)
    )


def test_repeated_or_missing_frame_ids(small):
    scene = _scenes(small)[1]  # {"FRAME_ID": ...} records
    states = small / "states" / f"{scene}.jsonl"
    _rewrite(states, lambda ls: ls[:5] + [ls[4]] + ls[6:])
    with pytest.raises(DawnDataError, match="line 6: frame 4 repeats the state record of line 5"):
        read_states(states)
    _rewrite(states, lambda ls: ls[:5] + ls[6:] + [ls[-1].replace('{"39"', '{"45"')])
    with pytest.raises(DawnDataError, match="skip frame"):
        read_states(states)


def test_options_arrive_as_strings(small):
    scenes = _scenes(small)
    src = CovlaSource(small, val_fraction="1", command="none", timestamp_unit="MS")
    rec = src.read_log(scenes[0])
    assert rec.split == "val" and {f.driving_command for f in rec.frames} == {None}
    assert {CovlaSource(small, test_fraction="1.0").split_of(s) for s in scenes} == {"test"}
    for bad in ({"pose": "gps"}, {"wheelbase": "long"}, {"val_fraction": "1.5"}, {"speed": "1"}):
        with pytest.raises(DawnDataError):
            CovlaSource(small, **bad)
    states = small / "states" / f"{scenes[0]}.jsonl"
    _rewrite(states, lambda ls: [line.replace('"orientations_ned"', '"orientations_x"') for line in ls])
    with pytest.raises(DawnDataError, match="yaw=orientation needs orientations_ned"):
        CovlaSource(small, yaw="orientation").read_log(scenes[0])
    # without orientations the heading comes from the yaw rate, from the scene's own first heading
    rec = CovlaSource(small).read_log(scenes[0])
    assert rec.frames[0].ego_yaw == 0.0 and rec.frames[0].ego_x == 0.0


def test_missing_states_folder_or_scenes(tmp_path):
    with pytest.raises(DawnDataError, match="not a CoVLA root"):
        CovlaSource(tmp_path).list_logs()
    (tmp_path / "states").mkdir()
    (tmp_path / "states" / "._2022-01-01--00-00-00--1_first.jsonl").write_bytes(b"\x00\x05")
    with pytest.raises(DawnDataError, match="no scene"):
        CovlaSource(tmp_path).list_logs()


# ---------------------------------------------------------------------------------------------
# Record parsing, property-based

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
vec3 = st.lists(finite, min_size=3, max_size=3)


@st.composite
def ego_states(draw) -> dict:
    ego = {"vEgo": draw(st.floats(0, 80, allow_nan=False)), "timestamp": draw(st.integers(0, 2**53))}
    optional = {
        "aEgo": finite, "steeringAngleDeg": finite,
        "leftBlinker": st.booleans(), "rightBlinker": st.booleans(),
        "velocities_calib": vec3, "accelerations_calib": vec3, "angular_velocities_calib": vec3,
        "orientations_ned": vec3, "positions_ecef": vec3, "gearShifter": st.sampled_from(["drive", "park"]),
    }  # fmt: skip
    for key in draw(st.lists(st.sampled_from(sorted(optional)), unique=True)):
        ego[key] = draw(optional[key])
    return ego


matrices = st.tuples(
    st.lists(st.lists(finite, min_size=3, max_size=3), min_size=3, max_size=3),
    st.lists(st.lists(finite, min_size=4, max_size=4), min_size=4, max_size=4),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    records=st.lists(st.tuples(ego_states(), matrices, st.booleans()), min_size=1, max_size=5),
    sep=st.sampled_from(["\n", "", " \r\n\t"]),
)
def test_state_records_round_trip(records, sep):
    text = sep.join(
        covla_format.dumps(
            covla_format.state_record(k, ego, np.zeros((2, 3)), np.array(K), np.array(E), wrapped)
        )
        for k, (ego, (K, E), wrapped) in enumerate(records)
    )
    parsed = [parse_state(v, "s.jsonl", line) for line, v in iter_json_records(text, "s.jsonl")]
    assert len(parsed) == len(records)
    for k, (p, (ego, (K, E), _)) in enumerate(zip(parsed, records)):
        assert p.frame_id == k and p.timestamp == ego["timestamp"] and p.v_ego == ego["vEgo"]
        assert p.line == 1 + k * sep.count("\n")
        assert p.a_ego == ego.get("aEgo") and p.steering_deg == ego.get("steeringAngleDeg")
        assert p.left_blinker == ego.get("leftBlinker") and p.right_blinker == ego.get("rightBlinker")
        for field, key in [("velocity_calib", "velocities_calib"), ("orientation_ned", "orientations_ned"),
                           ("acceleration_calib", "accelerations_calib"), ("position_ecef", "positions_ecef"),
                           ("angular_velocity_calib", "angular_velocities_calib")]:  # fmt: skip
            got = getattr(p, field)
            assert (got is None) == (key not in ego)
            if got is not None:
                np.testing.assert_allclose(got, ego[key], rtol=1e-6, atol=1e-6)  # written to 6 decimals
        np.testing.assert_allclose(p.intrinsic, K, atol=1e-6)
        np.testing.assert_allclose(p.extrinsic, E, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    caps=st.lists(
        st.tuples(
            st.fixed_dictionaries({"plain_caption": st.text(), "weather": st.text(), "road": st.text()}),
            st.booleans(),
        ),
        min_size=1,
        max_size=4,
    )
)
def test_caption_records_round_trip(caps):
    text = "\n".join(
        covla_format.dumps(covla_format.caption_record(k, c, w)) for k, (c, w) in enumerate(caps)
    )
    parsed = [parse_caption(v, "c.jsonl", line) for line, v in iter_json_records(text, "c.jsonl")]
    for k, (p, (c, wrapped)) in enumerate(zip(parsed, caps)):
        assert p.frame_id == (k if wrapped else None) and p.line == k + 1
        assert (p.plain_caption, p.weather, p.road) == (c["plain_caption"], c["weather"], c["road"])


BAD_VALUES = st.one_of(
    st.text(max_size=3),
    st.booleans(),
    st.lists(finite, max_size=2),
    st.just(float("nan")),
    st.just(10**400),
    st.dictionaries(st.text(max_size=2), finite, max_size=1),
)


@settings(max_examples=150, deadline=None)
@given(
    ego=ego_states(),
    wrapped=st.booleans(),
    mutation=st.sampled_from(["truncate", "field", "drop", "not_object", "matrix", "frame_id"]),
    key=st.sampled_from(["vEgo", "timestamp", "aEgo", "leftBlinker", "velocities_calib", "orientations_ned"]),
    bad=BAD_VALUES,
    cut=st.floats(0.0, 0.999),
)
def test_malformed_state_records_raise_dawn_data_error(ego, wrapped, mutation, key, bad, cut):
    rec = covla_format.state_record(7, ego, np.zeros((1, 3)), np.eye(3), np.eye(4), wrapped)
    body = rec["7"] if wrapped else rec["ego_state"]
    if mutation == "truncate":
        text = covla_format.dumps(rec)
        text = text[: int(cut * len(text))] or "{"
    else:
        if mutation == "field":
            body[key] = bad
        elif mutation == "drop":
            body.pop(key if key in ("vEgo", "timestamp") else "vEgo")
        elif mutation == "not_object":
            rec = [rec] if cut < 0.5 else bad
        elif mutation == "matrix":
            (rec["7"] if wrapped else rec)["intrinsic_matrix"] = bad
        elif mutation == "frame_id":
            if wrapped:
                body["frame_id"] = 8  # disagrees with the record's key
            else:
                rec["frame_id"] = -1 if cut < 0.5 else 1.5
        text = json.dumps(rec)
    assume(not (mutation == "field" and key == "leftBlinker" and isinstance(bad, bool)))
    with pytest.raises(DawnDataError) as e:
        for line, v in iter_json_records(text, "bad.jsonl"):
            parse_state(v, "bad.jsonl", line)
    assert e.value.path == "bad.jsonl" and e.value.problem.startswith("line 1")


@settings(max_examples=200, deadline=None)
@given(
    text=st.lists(
        st.sampled_from(list('{}[]":,0123456789.-eE tnrufalsNI\n') + ['"vEgo"', '"timestamp"', "1" * 5000])
    ).map("".join)
)
def test_arbitrary_text_parses_or_raises_dawn_data_error(text):
    try:
        for line, v in iter_json_records(text, "x.jsonl"):
            parse_state(v, "x.jsonl", line)
            parse_caption(v, "x.jsonl", line)
    except DawnDataError as e:
        assert e.path == "x.jsonl" and e.problem.startswith("line ")


def test_concatenated_records_report_their_lines():
    def one(k: int, v: float) -> str:
        rec = covla_format.state_record(k, {"vEgo": v, "timestamp": 5 + k}, np.zeros((1, 3)), np.eye(3),
                                        np.eye(4), wrapped=True)  # fmt: skip
        return covla_format.dumps(rec)

    text = one(0, 1.0) + one(1, 2.0) + "\n\n" + one(2, 3.0).replace('"vEgo":3.0', '"vEgo":"x"')
    values = iter_json_records(text, "s.jsonl")
    first = [parse_state(v, "s.jsonl", line) for line, v in itertools.islice(values, 2)]
    assert [(p.frame_id, p.line, p.v_ego) for p in first] == [(0, 1, 1.0), (1, 1, 2.0)]
    line, v = next(values)
    assert line == 3
    with pytest.raises(DawnDataError, match="line 3: vEgo must be a finite number"):
        parse_state(v, "s.jsonl", line)


_EXTRINSIC_3X4 = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2]]


@pytest.mark.parametrize(
    "value, shapes, expected",
    [
        ([1, 2.5, -3], ((3,),), np.array([1.0, 2.5, -3.0])),  # JSON ints are numbers
        (_EXTRINSIC_3X4, ((4, 4), (3, 4)), np.array(_EXTRINSIC_3X4, dtype=float)),  # the shape that fits
        ([True, 0.0, 0.0], ((3,),), None),  # a bool is not a number here
        ([1.0, "2", 3.0], ((3,),), None),
        ([1.0, 2.0], ((3,),), None),
        ([[1.0, 2.0, 3.0], [4.0, 5.0]], ((2, 3),), None),  # ragged
        ([[1.0, 2.0, 3.0]], ((3,),), None),  # nested one level too deep
        ([1.0, float("inf"), 3.0], ((3,),), None),
        ([1.0, 10**400, 3.0], ((3,),), None),  # no float64 holds it
        ({"x": 1.0}, ((3,),), None),
    ],
)  # fmt: skip
def test_state_arrays_are_finite_numbers_of_the_shape(value, shapes, expected) -> None:
    record = {"velocities_calib": value}
    if expected is None:
        with pytest.raises(DawnDataError, match="line 4: velocities_calib must be a finite"):
            _array(record, "velocities_calib", shapes, "s.jsonl", 4)
        return
    got = _array(record, "velocities_calib", shapes, "s.jsonl", 4)
    assert got.dtype == np.float64 and got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
