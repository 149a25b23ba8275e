"""PDMS (re-implementation) on constructed scenes: every sub-score, the aggregate, the reference
planner, 10 Hz agent tracks, the Savitzky-Golay filter, and the NAVSIM agent adapter's inputs."""

from __future__ import annotations

import importlib.util
import sys
import types
from types import SimpleNamespace

import numpy as np
import pytest
from shapely.geometry import box

from dawn_data.errors import DawnDataError
from dawn_data.image import resize_cover
from dawn_model import navsim_agent
from dawn_model.eval import pdms as P
from dawn_model.eval.reference_planner import hermite_path, idm_proposals
from dawn_model.eval.scenes import Boxes, Scene, agent_tracks

DT = 0.5
VEH = P.VehicleParameters()
FRONT = VEH.rear_axle_to_center + VEH.length / 2  # rear axle -> front bumper, 4.049 m
REAR = VEH.length / 2 - VEH.rear_axle_to_center  # rear axle -> rear bumper, 1.127 m
EGO_LANE = box(-100, -1.75, 250, 1.75)
LEFT_LANE = box(-100, 1.75, 250, 5.25)


def agent(track: str, x: float, y: float, vx: float = 0.0, vy: float = 0.0, category: str = "vehicle.car"):
    return (track, category, (x, y, 0.0, 4.5, 1.9, vx, vy))


def make_scene(
    speed: float, agents=lambda t: [], y0: float = 0.0, recorded_speed: float | None = None
) -> Scene:
    """Straight two-lane road along x; the recorded ego drives at `speed` along y = y0 (0: its lane centre).

    agents(t) -> [(track, category, (x, y, yaw, length, width, vx, vy))] at t seconds after the anchor.
    """
    hist = np.array([[speed * DT * (k - 3), 0.0, 0.0] for k in range(4)])
    fut = np.array([[speed * DT * k, 0.0, 0.0] for k in range(1, 13)])
    frames = []
    for k in range(13):
        rows = agents(k * DT)
        frames.append(
            Boxes(
                np.array([r[0] for r in rows], dtype=object),
                np.array([r[1] for r in rows], dtype=object),
                np.array([[*r[2]] for r in rows], dtype=np.float64).reshape(-1, 7),
            )
        )
    shift = lambda g: box(*(np.array(g.bounds) - [0, y0, 0, y0]))  # noqa: E731 (maps into the ego frame)
    rec = speed if recorded_speed is None else recorded_speed
    return Scene(
        window_id="road/00003",
        log_id="road",
        anchor_frame=3,
        dt=DT,
        history=hist,
        future=fut,
        velocity=np.array([speed, 0.0]),
        acceleration=np.zeros(2),
        yaw_rate=0.0,
        command=1,
        agents=frames,
        maps={
            "drivable_area": [shift(EGO_LANE.union(LEFT_LANE).envelope)],
            "lane": [shift(EGO_LANE), shift(LEFT_LANE)],
        },
        route=np.concatenate([hist, fut]) if speed > 0 else np.zeros((1, 3)),
        speeds=np.full(16, rec),
    )


def plan(x_of_t, y_of_t=lambda t: 0.0 * t) -> np.ndarray:
    """8 poses at 0.5 s from position functions of time; yaw from the direction of motion."""
    t = np.arange(1, 9) * DT
    x, y = x_of_t(t), y_of_t(t)
    dx, dy = np.gradient(np.concatenate([[0.0], x])), np.gradient(np.concatenate([[0.0], y]))
    yaw = np.where(np.hypot(dx, dy) > 1e-9, np.arctan2(dy, dx), 0.0)[1:]
    return np.stack([x, y, yaw], axis=-1)


def score(scene: Scene, poses: np.ndarray) -> dict[str, float]:
    out = P.per_scene_pdms({"plan": poses[None]}, [scene])["plan"]
    return {k: float(v[0]) for k, v in out.items()}


def sub_scores(scene: Scene, poses: np.ndarray) -> P.SubScores:
    inputs = P.prepare_inputs(scene)
    dense = P.dense_poses(poses[None])
    return P.score_states(P.ego_states(dense, scene.velocity, scene.acceleration), inputs)


def test_recorded_drive_on_a_free_road_scores_full_marks():
    scene = make_scene(10.0)
    s = score(scene, scene.gt_trajectory(8))
    assert s == pytest.approx({"NC": 1.0, "DAC": 1.0, "EP": 1.0, "TTC": 1.0, "C": 1.0, "PDMS": 1.0}, abs=1e-6)


def test_leaving_the_road_gives_dac_0():
    scene = make_scene(10.0)
    off = plan(lambda t: 10 * t, lambda t: -0.5 * t**2)  # drifts to y = -8 m, off the drivable area
    s = score(scene, off)
    assert s["DAC"] == 0.0 and s["PDMS"] == 0.0 and s["NC"] == 1.0


def test_rear_ending_a_stopped_car_gives_nc_0():
    scene = make_scene(10.0, lambda t: [agent("parked", 25.0, 0.0)])
    sub = sub_scores(scene, plan(lambda t: 10 * t))
    assert sub.nc[0] == 0.0
    # contact when the front bumper reaches the car's rear: 10 t + 4.049 = 25 - 2.25
    assert sub.collision_step[0] == pytest.approx(np.ceil((25 - 2.25 - FRONT) / 10 / 0.1), abs=1)
    assert score(scene, plan(lambda t: 10 * t))["PDMS"] == 0.0


def test_hitting_a_static_object_gives_nc_half():
    scene = make_scene(10.0, lambda t: [agent("cone", 25.0, 0.0, category="movable_object.barrier")])
    s = score(scene, plan(lambda t: 10 * t))
    assert s["NC"] == 0.5
    assert s["PDMS"] == pytest.approx(0.5 * (5 * s["TTC"] + 5 * s["EP"] + 2 * s["C"]) / 12)


def test_being_rear_ended_while_stopped_is_not_at_fault():
    # a car from behind at 8 m/s reaches the standing ego's rear after about 2 s
    scene = make_scene(0.0, lambda t: [agent("chaser", -20.0 + 8.0 * t, 0.0, vx=8.0)])
    standing = np.zeros((8, 3))
    sub = sub_scores(scene, standing)
    assert np.isinf(sub.collision_step[0]) and sub.nc[0] == 1.0
    s = score(scene, standing)
    # stopped ego: no TTC check; neither it nor the reference moves 5 m, so EP is 1
    assert s == pytest.approx({"NC": 1.0, "DAC": 1.0, "EP": 1.0, "TTC": 1.0, "C": 1.0, "PDMS": 1.0})


def test_being_rear_ended_while_moving_is_not_at_fault():
    scene = make_scene(3.0, lambda t: [agent("chaser", -15.0 + 12.0 * t, 0.0, vx=12.0)])
    sub = sub_scores(scene, plan(lambda t: 3 * t))
    assert sub.nc[0] == 1.0 and sub.ttc[0] == 1.0


def test_lateral_contact_is_at_fault_only_when_straddling_lanes():
    def side_swiper(y_start: float):
        # alongside the ego (centres level), drifting right at 1 m/s into it
        return lambda t: [agent("swiper", VEH.rear_axle_to_center + 10 * t, y_start - t, vx=10.0, vy=-1.0)]

    in_lane = make_scene(10.0, side_swiper(3.5))
    assert sub_scores(in_lane, plan(lambda t: 10 * t)).nc[0] == 1.0
    straddling = make_scene(10.0, side_swiper(3.5), y0=1.75)  # the ego drives on the lane divider
    assert sub_scores(straddling, plan(lambda t: 10 * t)).nc[0] == 0.0


def test_closing_on_a_slower_car_within_the_ttc_horizon_gives_ttc_0():
    lead_x0 = FRONT + 21.0 + 2.25  # 21 m bumper gap, closing at 5 m/s: still 1 m at 4 s
    lead = lambda t: [agent("lead", lead_x0 + 5.0 * t, 0.0, vx=5.0)]  # noqa: E731
    fast = make_scene(10.0, lead)
    sub = sub_scores(fast, plan(lambda t: 10 * t))
    assert sub.nc[0] == 1.0 and sub.ttc[0] == 0.0
    assert sub.ttc_step[0] >= 33  # the 0.9 s projection first overlaps once the gap is below 4.5 m
    slow = make_scene(5.0, lead)
    assert sub_scores(slow, plan(lambda t: 5 * t)).ttc[0] == 1.0


def test_harsh_brake_fails_comfort_a_gentle_one_passes():
    def braking(decel: float) -> np.ndarray:
        stop = 10.0 / decel
        return plan(
            lambda t: np.where(t < stop, 10 * t - 0.5 * decel * t**2, 10 * stop - 0.5 * decel * stop**2)
        )

    scene = make_scene(10.0)
    harsh = P.ego_states(P.dense_poses(braking(6.0)[None]), scene.velocity, scene.acceleration)
    checks = P.comfort_checks(harsh, 0.1)
    assert not checks["lon_accel"][0] and checks["yaw_rate"][0] and checks["lat_accel"][0]
    assert score(scene, braking(6.0))["C"] == 0.0
    assert score(scene, braking(1.0))["C"] == 1.0


def test_sharp_turn_fails_yaw_rate_and_lateral_bounds():
    scene = make_scene(10.0)
    w = 1.2  # rad/s: above 0.95, and 10 m/s x 1.2 rad/s = 12 m/s^2 lateral
    t = np.arange(1, 9) * DT
    arc = np.stack([10 / w * np.sin(w * t), 10 / w * (1 - np.cos(w * t)), w * t], axis=-1)
    states = P.ego_states(P.dense_poses(arc[None]), scene.velocity, scene.acceleration)
    checks = P.comfort_checks(states, 0.1)
    assert not checks["yaw_rate"][0] and not checks["lat_accel"][0]
    # the official simulator's bicycle state has no lateral acceleration
    official = P.ego_states(
        P.dense_poses(arc[None]), scene.velocity, scene.acceleration, lateral_acceleration=False
    )
    assert P.comfort_checks(official, 0.1)["lat_accel"][0]


def test_slow_trajectory_gets_partial_progress():
    scene = make_scene(5.0, recorded_speed=10.0)  # at 5 m/s on a road the recorded ego drove at 10 m/s
    s = score(scene, plan(lambda t: 5 * t))
    assert 0.55 < s["EP"] < 0.8  # 20 m against the reference's ~ 29 m (accelerating at <= 1.5 m/s^2)
    assert s["PDMS"] == pytest.approx((5 * s["EP"] + 5 + 2) / 12)
    # the reference's own proposal at the speed limit is the one chosen
    reference = P.reference_for(P.prepare_inputs(scene))
    assert reference.index == 4 and 26.0 < reference.weighted_progress < 32.0


def test_reference_planner_stops_behind_a_stopped_car_and_cruises_on_a_free_road():
    scene = make_scene(10.0, lambda t: [agent("parked", 40.0, 0.0)])
    inputs = P.prepare_inputs(scene)
    tracks = inputs.tracks
    args = (inputs.polygons, tracks.state, tracks.is_agent, VEH.length, VEH.width, VEH.rear_axle_to_center)
    poses = idm_proposals(scene.route, 10.0, scene.speeds, *args)
    assert poses.shape == (5, 41, 3) and np.all(np.diff(poses[..., 0], axis=1) >= -1e-9)
    front = poses[-1, :, 0] + FRONT
    assert front.max() < 40.0 - 2.25  # never reaches the car's rear
    states = P.ego_states(poses, scene.velocity, scene.acceleration)
    assert P.score_states(states, inputs).nc.min() == 1.0
    free = make_scene(10.0)
    inputs = P.prepare_inputs(free)
    poses = idm_proposals(
        free.route,
        10.0,
        free.speeds,
        inputs.polygons,
        inputs.tracks.state,
        inputs.tracks.is_agent,
        VEH.length,
        VEH.width,
        VEH.rear_axle_to_center,
    )
    speeds = np.hypot(*np.diff(poses[:, :, :2], axis=1).transpose(2, 0, 1)) / 0.1
    # cruising at the limit (within 1%: IDM still feels the end of the 210 m route)
    np.testing.assert_allclose(speeds[-1], 10.0, rtol=0.01)
    assert speeds[0, -1] == pytest.approx(2.0, abs=0.1)  # the 0.2 fraction slows to 2 m/s


def test_hermite_path_passes_through_the_recorded_poses_with_continuous_heading():
    r = 30.0
    a = np.linspace(0, 1.2, 9)
    route = np.stack([r * np.sin(a), r * (1 - np.cos(a)), a], axis=-1)
    path = hermite_path(route, extension_m=10.0)
    for p in route:
        assert np.hypot(*(path - p[:2]).T).min() < 1e-9
    heading = np.unwrap(np.arctan2(*np.diff(path, axis=0).T[::-1]))
    assert np.abs(np.diff(heading)).max() < 0.03  # no kinks at the recorded poses
    # the straight extension along the last heading
    end = route[-1, :2] + 10.0 * np.array([np.cos(a[-1]), np.sin(a[-1])])
    np.testing.assert_allclose(path[-1], end, atol=1e-9)


def test_dense_states_of_a_constant_speed_drive():
    poses = plan(lambda t: 10 * t)[None]
    dense = P.dense_poses(poses)
    assert dense.shape == (1, 41, 3)
    np.testing.assert_allclose(dense[0, :, 0], np.arange(41))
    states = P.ego_states(dense, np.array([10.0, 0.0]), np.zeros(2))
    np.testing.assert_allclose(states[0, :, P.S_VX], 10.0, atol=1e-9)
    np.testing.assert_allclose(states[0, :, P.S_AX], 0.0, atol=1e-9)
    with pytest.raises(ValueError):
        P.dense_poses(poses[:, :6])  # 3 s do not cover the 4 s horizon


def test_scene_without_a_drivable_area_is_refused():
    scene = make_scene(10.0)
    scene.maps = {}
    with pytest.raises(Exception, match="drivable_area"):
        P.prepare_inputs(scene)


def test_agent_tracks_interpolate_by_track_id():
    def boxes(t: float):
        rows = [agent("once", 7.0, 3.0)] if t == 0 else []
        if t <= 0.5:
            rows.append(agent("moving", 20.0 * t, 0.0, vx=20.0))
        return rows

    tracks = agent_tracks(make_scene(10.0, boxes))
    assert tracks.present.shape == (51, 2) and tracks.times[-1] == pytest.approx(5.0)
    j = tracks.track_id.index("moving")
    np.testing.assert_allclose(tracks.state[:6, j, 0], [0, 2, 4, 6, 8, 10])
    assert tracks.present[:6, j].all() and not tracks.present[6:, j].any()
    k = tracks.track_id.index("once")
    assert tracks.present[:, k].all() and np.allclose(tracks.state[:, k, :2], [7.0, 3.0])
    assert tracks.first_speed[j] == pytest.approx(20.0) and tracks.is_agent.all()
    # a source without box velocities: they come from the track's positions
    unknown = agent_tracks(make_scene(10.0, lambda t: [agent("m", 20.0 * t, 0.0, vx=np.nan, vy=np.nan)]))
    np.testing.assert_allclose(unknown.state[:, 0, 3], 20.0)
    assert unknown.first_speed[0] == pytest.approx(20.0)


@pytest.mark.skipif(importlib.util.find_spec("scipy") is None, reason="scipy not installed")
def test_savgol_equals_scipy():
    from scipy.signal import savgol_filter

    y = np.random.default_rng(0).normal(size=(3, 41))
    cases = [
        (41, 2, 0),
        (8, 2, 0),
        (41, 2, 1),
        (5, 2, 1),
        (5, 3, 2),
        (15, 2, 1),
        (8, 3, 1),
    ]  # even and odd windows
    for window, order, deriv in cases:
        ref = savgol_filter(y, window_length=window, polyorder=order, deriv=deriv, delta=0.1, axis=-1)
        np.testing.assert_allclose(P.savgol(y, window, order, deriv, 0.1), ref, atol=1e-9)


def test_evaluate_pdms_averages_in_percent():
    scenes = [make_scene(10.0), make_scene(10.0, lambda t: [agent("parked", 25.0, 0.0)])]
    go = np.stack([plan(lambda t: 10 * t)] * 2)
    out = P.evaluate_pdms({"go": go}, scenes)["go"]
    assert out["NC"] == pytest.approx(50.0) and out["PDMS"] == pytest.approx(50.0) and out["scenes"] == 2


# ---------------------------------------------------------------------------------------------
# NAVSIM agent adapter


def navsim_like_input(frames: int = 4):
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8) for _ in range(frames)]
    poses = [
        [-4.5 * (frames - 1 - k), 0.1 * (frames - 1 - k), -0.05 * (frames - 1 - k)] for k in range(frames)
    ]
    statuses = [
        SimpleNamespace(
            ego_pose=np.array(p, dtype=np.float32),
            ego_velocity=np.array([9.0, 0.2], dtype=np.float32),
            ego_acceleration=np.array([0.5, -0.1], dtype=np.float32),
            driving_command=np.array([0, 0, 1, 0]),
        )
        for p in poses
    ]
    cameras = [SimpleNamespace(cam_f0=SimpleNamespace(image=img)) for img in images]
    return SimpleNamespace(ego_statuses=statuses, cameras=cameras), images


def test_navsim_input_conversion():
    agent_input, images = navsim_like_input()
    clip = navsim_agent.front_camera_clip(agent_input)
    assert clip.shape == (4, 256, 512, 3) and clip.dtype == np.uint8
    np.testing.assert_array_equal(clip[2], resize_cover(images[2], 512, 256))
    status = navsim_agent.ego_status_input(agent_input)
    assert status.command == 2  # one-hot (left, forward, right, unknown)
    np.testing.assert_allclose(status.velocity, [9.0, 0.2])
    np.testing.assert_allclose(status.acceleration, [0.5, -0.1], rtol=1e-6)
    assert status.yaw_rate == pytest.approx(0.05 / 0.5)
    np.testing.assert_allclose(status.history[0], [-13.5, 0.3, -0.15], rtol=1e-6)
    assert navsim_agent.command_index([0, 0, 0, 0]) == 3 and navsim_agent.command_index([1, 0, 0, 0]) == 0
    with pytest.raises(ValueError):
        navsim_agent.command_index([1, 0, 0])
    agent_input.cameras[1].cam_f0.image = None
    with pytest.raises(ValueError, match="CAM_F0"):
        navsim_agent.front_camera_clip(agent_input)
    with pytest.raises(ValueError):
        navsim_agent.trajectory_poses(np.zeros((6, 3)))
    with pytest.raises(ValueError):
        navsim_agent.trajectory_poses(np.full((8, 3), np.nan))


@pytest.mark.skipif(importlib.util.find_spec("navsim") is not None, reason="navsim is installed")
def test_navsim_adapter_imports_without_navsim_and_fails_clearly_when_used():
    import dawn_model.navsim_agent as mod  # importing works

    with pytest.raises(ImportError, match="navsim"):
        mod.DawnNavsimAgent  # noqa: B018 (the attribute access is the test)
    with pytest.raises(ImportError, match="navsim"):
        from dawn_model.navsim_agent import DawnNavsimAgent  # noqa: F401
    with pytest.raises(AttributeError):
        mod.NoSuchThing  # noqa: B018


def test_navsim_adapter_class_against_navsim_shaped_modules(monkeypatch, tmp_path):
    """The agent class built on stand-ins with NAVSIM v1's names and signatures."""

    class AbstractAgent:
        def __init__(self, requires_scene: bool = False):
            self.requires_scene = requires_scene

    class SensorConfig:
        FIELDS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0", "lidar_pc")

        @classmethod
        def build_no_sensors(cls):
            import dataclasses

            make = dataclasses.make_dataclass("SensorConfig", [(f, object) for f in cls.FIELDS])
            return make(*([False] * len(cls.FIELDS)))

    class Trajectory:
        def __init__(self, poses, trajectory_sampling):
            self.poses, self.trajectory_sampling = poses, trajectory_sampling

    class TrajectorySampling:
        def __init__(self, time_horizon, interval_length):
            self.num_poses = int(round(time_horizon / interval_length))
            self.interval_length = interval_length

    modules = {
        "navsim": types.ModuleType("navsim"),
        "navsim.agents": types.ModuleType("navsim.agents"),
        "navsim.agents.abstract_agent": SimpleNamespace(AbstractAgent=AbstractAgent),
        "navsim.common": types.ModuleType("navsim.common"),
        "navsim.common.dataclasses": SimpleNamespace(SensorConfig=SensorConfig, Trajectory=Trajectory),
        "nuplan": types.ModuleType("nuplan"),
        "nuplan.planning": types.ModuleType("nuplan.planning"),
        "nuplan.planning.simulation": types.ModuleType("nuplan.planning.simulation"),
        "nuplan.planning.simulation.trajectory": types.ModuleType("nuplan.planning.simulation.trajectory"),
        "nuplan.planning.simulation.trajectory.trajectory_sampling": SimpleNamespace(
            TrajectorySampling=TrajectorySampling
        ),
    }
    for name, mod in modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    navsim_agent._agent_class.cache_clear()
    try:
        seen = {}

        def plan(clip, status, command):
            seen.update(clip=clip.shape, command=command, vx=status.velocity[0])
            return np.arange(24, dtype=np.float64).reshape(8, 3)

        ckpt = tmp_path / "model.safetensors"
        ckpt.write_bytes(b"weights")
        Agent = navsim_agent.DawnNavsimAgent
        agent = Agent(str(ckpt), load_planner=lambda path: plan)
        assert agent.name() == "DawnNavsimAgent" and agent.requires_scene is False
        config = agent.get_sensor_config()
        assert config.cam_f0 == [0, 1, 2, 3] and config.cam_b0 is False and config.lidar_pc is False
        agent.initialize()
        traj = agent.compute_trajectory(navsim_like_input()[0])
        assert seen == {"clip": (4, 256, 512, 3), "command": 2, "vx": pytest.approx(9.0)}
        assert traj.poses.dtype == np.float32 and traj.poses.shape == (8, 3) and traj.poses[7, 2] == 23
        assert traj.trajectory_sampling.num_poses == 8
        with pytest.raises(FileNotFoundError):
            Agent(str(tmp_path / "missing.ckpt"), load_planner=lambda path: plan).initialize()
        # without a planner of its own the agent loads the DAWN checkpoint itself, on initialize()
        with pytest.raises(DawnDataError, match="not a training checkpoint"):
            Agent(str(ckpt)).initialize()
    finally:
        navsim_agent._agent_class.cache_clear()
