"""nuScenes: the synthetic corpus loads in the official devkit, and NuScenesSource reads it back."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from shapely import wkb as shapely_wkb
from shapely.geometry import LineString, Point

from dawn_data.errors import DawnDataError
from dawn_data.geometry import quaternion_wxyz_yaw
from dawn_data.sources.nuscenes import NuScenesSource
from dawn_data.synth import nuscenes_format, render
from dawn_data.synth.world import simulate_log

pytest.importorskip("nuscenes")
from nuscenes.map_expansion.map_api import NuScenesMap  # noqa: E402
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.data_classes import LidarPointCloud  # noqa: E402
from nuscenes.utils.geometry_utils import points_in_box  # noqa: E402

# Seed 4 puts both roads at positive coordinates, where the devkit's map mask can hold them.
LOGS, SECONDS, SEED = 2, 8.0, 4
SIZE = (320, 180)
HEX32 = re.compile(r"^[0-9a-f]{32}$")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nuscenes") / "synth"
    nuscenes_format.write(out, logs=LOGS, seconds=SECONDS, seed=SEED, image_size=SIZE)
    return out


@pytest.fixture(scope="module")
def nusc(corpus: Path) -> NuScenes:
    return NuScenes("v1.0-mini", str(corpus), verbose=False)


@pytest.fixture(scope="module")
def sims() -> list:
    return [simulate_log(SEED, i, seconds=SECONDS) for i in range(LOGS)]


def chain(nusc: NuScenes, table: str, first: str) -> list[dict]:
    out, token = [], first
    while token:
        out.append(nusc.get(table, token))
        token = out[-1]["next"]
    return out


def test_devkit_loads_every_table_with_linked_keyframes_and_sweeps(
    corpus: Path, nusc: NuScenes, sims
) -> None:
    assert sorted(p.stem for p in (corpus / "v1.0-mini").glob("*.json")) == sorted(nusc.table_names)
    assert len(nusc.scene) == LOGS
    assert [s["name"] for s in nusc.scene] == ["scene-0061", "scene-0103"]  # official mini names
    for scene, sim in zip(nusc.scene, sims):
        samples = chain(nusc, "sample", scene["first_sample_token"])
        assert scene["nbr_samples"] == len(samples) == int(2 * SECONDS)
        assert samples[-1]["token"] == scene["last_sample_token"]
        assert np.all(np.diff([s["timestamp"] for s in samples]) == 500_000)  # 2 Hz
        cams = chain(nusc, "sample_data", samples[0]["data"]["CAM_FRONT"])
        assert len(cams) == sim.n  # every 10 Hz step, keyframes and sweeps
        keys = [sd for sd in cams if sd["is_key_frame"]]
        sweeps = [sd for sd in cams if not sd["is_key_frame"]]
        assert [sd["token"] for sd in keys] == [s["data"]["CAM_FRONT"] for s in samples]
        assert all(sd["filename"].startswith("samples/CAM_FRONT/") for sd in keys)
        assert len(sweeps) == sim.n - len(samples)
        for sd in sweeps:
            assert sd["filename"].startswith("sweeps/CAM_FRONT/") and sd["fileformat"] == "jpg"
            owner = nusc.get("sample", sd["sample_token"])  # the next keyframe, or the last one
            assert owner["timestamp"] > sd["timestamp"] or owner["next"] == ""
        for sd in cams:
            path = corpus / sd["filename"]
            assert path.is_file() and (sd["width"], sd["height"]) == SIZE
        assert {nusc.get("ego_pose", sd["ego_pose_token"])["timestamp"] for sd in cams} == set(
            sim.t_us.tolist()
        )
        assert len(samples[0]["anns"]) == len(sim.agents_at(0))

    for record in nusc.sample + nusc.sample_data + nusc.sample_annotation + nusc.instance + nusc.ego_pose:
        assert HEX32.match(record["token"])
    assert [v["token"] for v in nusc.visibility] == ["1", "2", "3", "4"]
    for inst in nusc.instance:
        anns = chain(nusc, "sample_annotation", inst["first_annotation_token"])
        assert len(anns) == inst["nbr_annotations"] and anns[-1]["token"] == inst["last_annotation_token"]
        assert nusc.get("category", inst["category_token"])["name"].startswith("vehicle.")
    attributes = {
        nusc.get("attribute", t)["name"] for a in nusc.sample_annotation for t in a["attribute_tokens"]
    }
    assert "vehicle.parked" in attributes and "vehicle.moving" in attributes
    assert {a["visibility_token"] for a in nusc.sample_annotation} <= {"1", "2", "3", "4"}

    cs = nusc.get("calibrated_sensor", nusc.sample_data[0]["calibrated_sensor_token"])
    np.testing.assert_allclose(cs["camera_intrinsic"], render.front_camera(*SIZE).intrinsics)
    for m in nusc.map:
        assert (corpus / m["filename"]).is_file() and m["filename"].endswith(".png")
    assert {log["token"] for log in nusc.log} <= {t for m in nusc.map for t in m["log_tokens"]}
    # The devkit's mask puts the global origin at its bottom-left corner (10 px/m): the road's
    # centre line is on it, and 25 m beside it is not. The road's two end points lie exactly on
    # the drivable polygon's edge, so a few points at each end are left out.
    mask = nusc.get("map", nusc.log[0]["map_token"])["mask"]
    for sim in sims:
        road = sim.road
        normal = np.stack([-np.sin(road.heading), np.cos(road.heading)], -1)
        beside = road.centerline + (road.half_width + 25.0) * normal
        for pts, expected in ((road.centerline, True), (beside, False)):
            assert np.all(pts > 0)  # the world places every log at positive coordinates
            pts = pts[5:-5]
            assert len(pts) > 50
            assert np.all(mask.is_on_mask(pts[:, 0], pts[:, 1]) == expected)


def test_lidar_keyframes_count_the_points_in_each_box(nusc: NuScenes) -> None:
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sample = nusc.get("sample", sample["next"])
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    assert lidar["is_key_frame"] and lidar["fileformat"] == "pcd"
    cloud = LidarPointCloud.from_file(nusc.get_sample_data_path(lidar["token"]))
    assert cloud.points.shape[1] > 1000
    _, boxes, _ = nusc.get_sample_data(lidar["token"])  # boxes in the sensor frame
    counted = np.array([points_in_box(b, cloud.points[:3], wlh_factor=1.001).sum() for b in boxes])
    stored = np.array([nusc.get("sample_annotation", b.token)["num_lidar_pts"] for b in boxes])
    # Returns lie on the box faces; float32 storage and the 0.1 % margin move a few across.
    assert np.all(np.abs(counted - stored) <= np.maximum(2, 0.01 * stored)) and stored.max() > 20
    assert (stored == 0).any() and (stored > 0).sum() >= 3  # far or hidden boxes get no returns


def test_map_expansion_loads_with_drivable_area_and_lanes(corpus: Path, nusc: NuScenes, sims) -> None:
    location = nusc.log[0]["location"]
    nmap = NuScenesMap(dataroot=str(corpus), map_name=location)
    assert len(nmap.drivable_area) == LOGS and len(nmap.lane) == 2 * LOGS
    for lane in nmap.lane:  # right-hand traffic: the dashed centre line on the left, a solid edge right
        assert {s["segment_type"] for s in lane["left_lane_divider_segments"]} == {"DOUBLE_DASHED_WHITE"}
        assert {s["segment_type"] for s in lane["right_lane_divider_segments"]} == {"SINGLE_SOLID_WHITE"}
    for sim, da in zip(sims, nmap.drivable_area):
        (poly,) = [nmap.extract_polygon(t) for t in da["polygon_tokens"]]
        truth = sim.road.drivable_area()
        assert poly.symmetric_difference(truth).area < 1e-3 * truth.area
        for j in range(0, sim.n, 10):
            x, y = sim.ego[j, :2]
            assert nmap.record_on_point(x, y, "drivable_area") == da["token"]
            lane = nmap.get_closest_lane(x, y, radius=5.0)
            assert (
                nmap.extract_polygon(nmap.get("lane", lane)["polygon_token"])
                .buffer(0.5)
                .contains(Point(x, y))
            )
            # The ego's lane runs its way: the arcline path heading near the ego matches its yaw.
            poses = np.array(nmap.discretize_lanes([lane], 0.5)[lane])
            k = int(np.argmin(np.hypot(poses[:, 0] - x, poses[:, 1] - y)))
            assert abs(np.angle(np.exp(1j * (poses[k, 2] - sim.ego[j, 3])))) < 0.2


def test_same_seed_gives_the_same_bytes(tmp_path: Path) -> None:
    def digest(root: Path) -> dict[str, str]:
        return {
            str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in root.rglob("*")
            if p.is_file()
        }

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 5), (b, 5), (c, 6)):
        nuscenes_format.write(out, logs=1, seconds=3.0, seed=seed, image_size=(160, 90))
    assert digest(a) == digest(b)
    assert digest(a) != digest(c)
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary build folder was renamed away


def test_read_log_matches_the_world(corpus: Path, sims) -> None:
    src = NuScenesSource(corpus)
    assert src.version == "v1.0-mini" and src.list_logs() == ["scene-0061", "scene-0103"]
    for name, sim, split in zip(src.list_logs(), sims, ("train", "val")):
        log = src.read_log(name)
        assert log.split == split and log.source == "nuscenes" and log.map_location == "boston-seaport"
        np.testing.assert_allclose(log.camera.intrinsics, render.front_camera(*SIZE).intrinsics)
        np.testing.assert_allclose(log.camera.sensor2ego, render.front_camera(*SIZE).sensor2ego, atol=1e-9)
        keys = np.arange(0, sim.n, 5)
        assert len(log.frames) == len(keys)
        got = np.array(
            [
                [f.ego_x, f.ego_y, f.ego_yaw, f.ego_vx, f.ego_vy, f.ego_ax, f.ego_ay, f.ego_yaw_rate]
                for f in log.frames
            ]
        )
        truth = sim.ego[keys][:, [0, 1, 3, 4, 5, 6, 7, 8]]
        assert [f.timestamp_us for f in log.frames] == sim.t_us[keys].tolist()
        np.testing.assert_allclose(got[:, :2], truth[:, :2], atol=0.01)
        assert np.abs(np.angle(np.exp(1j * (got[:, 2] - truth[:, 2])))).max() < 1e-3
        # The CAN bus pose message at the keyframe's time is the world's ego state then.
        np.testing.assert_allclose(got[:, 3:], truth[:, 3:], atol=1e-9)
        assert (
            all(f.driving_command in (0, 1, 2) for f in log.frames[:-1])
            and log.frames[-1].driving_command == 3
        )

        velocity_err, chord_err = [], []
        for k, (f, j) in enumerate(zip(log.frames, keys)):
            before = {a.track_id: a for a in sim.agents_at(int(keys[k - 1]))} if k else {}
            truth_agents = sorted(sim.agents_at(int(j)), key=lambda a: (a.x, a.y))
            agents = sorted(f.agents, key=lambda a: (a.x, a.y))
            assert len(agents) == len(truth_agents)
            for a, t in zip(agents, truth_agents):
                assert HEX32.match(a.track_id) and a.category == t.category
                np.testing.assert_allclose([a.x, a.y, a.z], [t.x, t.y, t.z], atol=0.01)
                np.testing.assert_allclose(
                    [a.length, a.width, a.height], [t.length, t.width, t.height], atol=0.01
                )
                assert abs(np.angle(np.exp(1j * (a.yaw - t.yaw)))) < 1e-3
                assert (a.vx is None) == (t.track_id not in before)
                if a.vx is not None:
                    velocity_err.append(np.hypot(a.vx - t.vx, a.vy - t.vy))
                    p = before[t.track_id]
                    chord = (t.x - p.x) / 0.5, (t.y - p.y) / 0.5
                    chord_err.append(np.hypot(a.vx - chord[0], a.vy - chord[1]))

        # The backward difference to the previous annotation (0.5 s earlier), nothing later: it
        # is the chord of the last half second, which trails the true velocity by about
        # accel * 0.25 s (up to ~2 m/s where the lead brakes to a stop).
        assert max(chord_err) < 1e-3
        assert np.median(velocity_err) < 0.15 and max(velocity_err) < 2.0
        assert all(a.vx is None for a in log.frames[0].agents)  # no earlier annotation: unknown

        image = log.frames[0].image()
        assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.uint8
        rendered = render.render(sim, 0, render.front_camera(*SIZE))
        assert np.abs(image.astype(int) - rendered.astype(int)).mean() < 6  # JPEG round trip, RGB order

        layers = {m.layer: [shapely_wkb.loads(b) for b in m.wkb] for m in log.maps}
        assert set(layers) == {"drivable_area", "lane"}
        path = LineString(got[:, :2])
        drivable = layers["drivable_area"][0]
        assert all(drivable.contains(Point(p)) for p in got[:, :2])
        assert drivable.within(path.buffer(100.0 + 1e-6))  # cropped to the neighbourhood


def table_copy(corpus: Path, dst: Path) -> Path:
    """A root sharing the corpus' images and maps, with its own copy of the tables."""
    dst.mkdir()
    shutil.copytree(corpus / "v1.0-mini", dst / "v1.0-mini")
    for name in ("samples", "sweeps", "maps"):
        (dst / name).symlink_to(corpus / name)
    return dst


def test_missing_or_broken_table_names_the_file(corpus: Path, tmp_path: Path) -> None:
    missing = table_copy(corpus, tmp_path / "missing")
    (missing / "v1.0-mini" / "sample_annotation.json").unlink()
    with pytest.raises(DawnDataError) as e:
        NuScenesSource(missing).list_logs()
    assert e.value.path == str(missing / "v1.0-mini" / "sample_annotation.json")

    broken = table_copy(corpus, tmp_path / "broken")
    (broken / "v1.0-mini" / "ego_pose.json").write_text('[{"token": "ab", ')
    with pytest.raises(DawnDataError) as e:
        NuScenesSource(broken).list_logs()
    assert e.value.path == str(broken / "v1.0-mini" / "ego_pose.json") and "JSON" in e.value.problem

    with pytest.raises(DawnDataError) as e:
        NuScenesSource(tmp_path / "nothing-here")
    assert "v1.0-" in e.value.problem


def test_corrupt_or_missing_jpeg_fails_when_loaded(corpus: Path, tmp_path: Path) -> None:
    root = table_copy(corpus, tmp_path / "images")
    (root / "samples").unlink()
    shutil.copytree(corpus / "samples", root / "samples")
    log = NuScenesSource(root).read_log("scene-0061")  # reading the tables touches no image
    truncated, garbage, gone = (Path(f.image_path) for f in log.frames[:3])
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    garbage.write_bytes(b"this is not a jpeg" * 10)
    gone.unlink()
    for frame, path in zip(log.frames[:3], (truncated, garbage, gone)):
        with pytest.raises(DawnDataError) as e:
            frame.image()
        assert e.value.path == str(path)
    assert log.frames[3].image().shape == (SIZE[1], SIZE[0], 3)


def test_scene_names_and_tables_are_json_lists(corpus: Path) -> None:
    names = nuscenes_format.scene_names(12)
    assert names[:10] == list(nuscenes_format.MINI_SCENES) and names[10:] == ["scene-2001", "scene-2002"]
    for path in (corpus / "v1.0-mini").glob("*.json"):
        rows = json.loads(path.read_text())
        assert isinstance(rows, list) and all("token" in r for r in rows)
    pose = json.loads((corpus / "can_bus" / "scene-0061_pose.json").read_text())
    assert len(pose) == int(SECONDS * 10) and set(pose[0]) == {
        "utime",
        "pos",
        "orientation",
        "vel",
        "accel",
        "rotation_rate",
    }


def test_can_bus_expansion_has_what_the_devkit_api_reads(corpus: Path, sims) -> None:
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    can = NuScenesCanBus(dataroot=str(corpus))
    for scene, sim in zip(("scene-0061", "scene-0103"), sims):
        pose = can.get_messages(scene, "pose")
        assert len(pose) == sim.n and [m["utime"] for m in pose] == sim.t_us.tolist()
        for m, row in zip(pose, sim.ego):
            assert set(m) == {"utime", "pos", "orientation", "vel", "accel", "rotation_rate"}
            assert len(m["pos"]) == 3 and len(m["orientation"]) == 4
            np.testing.assert_allclose(m["pos"][:2], row[:2])
            np.testing.assert_allclose(m["vel"][:2], row[4:6])
            np.testing.assert_allclose(m["accel"][:2], row[6:8])
            assert m["rotation_rate"][2] == pytest.approx(row[8])
            assert quaternion_wxyz_yaw(m["orientation"]) == pytest.approx(row[3])
        monitor = can.get_messages(scene, "vehicle_monitor")
        assert [m["utime"] for m in monitor] == sim.t_us[::5].tolist()  # 2 Hz
        speed = np.hypot(sim.ego[::5, 4], sim.ego[::5, 5]) * 3.6
        np.testing.assert_allclose([m["vehicle_speed"] for m in monitor], speed, atol=0.006)
        meta = can.get_messages(scene, "meta")
        assert meta["pose"]["message_count"] == sim.n and meta["pose"]["message_freq"] == pytest.approx(10.0)
        route, poses = can.get_pose_and_route(scene, print_warnings=False)
        assert route.shape[1] == 2 and poses.shape == (sim.n, 2)
    assert can.list_misaligned_routes() == []  # the ego drives on its route


def test_without_can_bus_dynamics_are_causal_differences_of_every_ego_pose(
    corpus: Path, sims, tmp_path: Path
) -> None:
    root = table_copy(corpus, tmp_path / "no-can")
    log = NuScenesSource(root).read_log("scene-0061")
    sim = sims[0]
    keys = np.arange(0, sim.n, 5)
    got = np.array(
        [[f.ego_vx, f.ego_vy, f.ego_ax, f.ego_ay, f.ego_yaw_rate] for f in log.frames[1:]], dtype=np.float64
    )
    truth = sim.ego[keys[1:]][:, 4:9]
    # the first keyframe has no earlier pose: nothing is known, nothing is invented
    first = log.frames[0]
    assert first.ego_vx is None and first.ego_ax is None and first.ego_yaw_rate is None
    # derivatives of the 10 Hz poses (camera sweeps and keyframes), not of the 2 Hz keyframes
    err = np.abs(got - truth)
    assert err[:, :2].max() < 0.05  # vx, vy m/s
    assert np.median(err[:, 2:4]) < 0.1 and err[:, 2:4].max() < 1.0  # ax, ay m/s^2
    assert err[:, 4].max() < 0.01  # yaw rate rad/s


def test_a_malformed_can_bus_file_names_it(corpus: Path, tmp_path: Path) -> None:
    root = table_copy(corpus, tmp_path / "bad-can")
    shutil.copytree(corpus / "can_bus", root / "can_bus")
    path = root / "can_bus" / "scene-0061_pose.json"
    messages = json.loads(path.read_text())
    messages[3]["vel"] = [1.0, "fast", 0.0]
    path.write_text(json.dumps(messages))
    with pytest.raises(DawnDataError) as e:
        NuScenesSource(root).read_log("scene-0061")
    assert str(path) in str(e.value) and "vel" in str(e.value)
    path.write_text("[{")
    with pytest.raises(DawnDataError, match="not valid JSON"):
        NuScenesSource(root).read_log("scene-0061")
