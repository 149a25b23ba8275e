"""The synthetic world: determinism, physical consistency, safety, and what the camera shows."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import shapely

from dawn_data.geometry import to_ego_frame
from dawn_data.synth.render import ASPHALT, SHOULDER, camera, front_camera, render
from dawn_data.synth.world import (
    EGO_FIELDS,
    EGO_HEIGHT,
    EGO_LENGTH,
    EGO_WIDTH,
    MAX_RADIUS,
    MIN_RADIUS,
    REGION_COLUMNS,
    SynthLog,
    Track,
    make_road,
    region_size,
    simulate_log,
)

SEED = 5
N_LOGS = 10


@cache
def _log(seed: int, index: int, seconds: float = 20.0) -> SynthLog:
    return simulate_log(seed, index, seconds)


def _logs() -> list[SynthLog]:
    return [_log(SEED, i) for i in range(N_LOGS)]


def _boxes(x, y, yaw, length, width) -> np.ndarray:
    """Shapely polygons of oriented boxes; all arguments broadcast to (B,)."""
    x, y, yaw, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, length, width))
    )
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.stack([(1, 1), (-1, 1), (-1, -1), (1, -1)]) * 0.5  # (4, 2) in units of (length, width)
    lx, ly = corners[:, 0] * length[:, None], corners[:, 1] * width[:, None]  # (B, 4)
    gx = x[:, None] + c[:, None] * lx - s[:, None] * ly
    gy = y[:, None] + s[:, None] * lx + c[:, None] * ly
    return shapely.polygons(np.stack([gx, gy], -1))


def _central(v: np.ndarray, h: float) -> np.ndarray:
    return (v[2:] - v[:-2]) / (2 * h)


# ---------------------------------------------------------------------------------------------
# Simulation


def test_deterministic_per_seed_and_index():
    a, b = simulate_log(3, 1, seconds=6.0), simulate_log(3, 1, seconds=6.0)
    assert a.name == b.name and a.n == b.n == 60
    np.testing.assert_array_equal(a.ego, b.ego)
    np.testing.assert_array_equal(a.t_us, b.t_us)
    np.testing.assert_array_equal(a.road.centerline, b.road.centerline)
    assert [t.track_id for t in a.tracks] == [t.track_id for t in b.tracks]
    for ta, tb in zip(a.tracks, b.tracks):
        np.testing.assert_array_equal(ta.states, tb.states)
    c = simulate_log(3, 2, seconds=6.0)
    assert c.name != a.name
    assert not np.allclose(c.ego[:, :2] - c.ego[0, :2], a.ego[:, :2] - a.ego[0, :2])
    d = simulate_log(4, 1, seconds=6.0)
    assert d.name != a.name and not np.array_equal(d.road.curvature, a.road.curvature)


def test_log_layout_and_types():
    log = _log(SEED, 0)
    assert log.n == 200 and log.hz == 10.0
    assert log.ego.shape == (200, len(EGO_FIELDS)) and log.t_us.dtype == np.int64
    assert np.all(np.diff(log.t_us) == 100_000) and 1.5e15 < log.t_us[0] < 1.7e15
    assert np.all(log.ego[:, 2] == 0.0)
    assert np.all(np.abs(log.ego[:, 3]) <= np.pi)
    assert log.map_location.startswith("synth-town")
    ids = [t.track_id for t in log.tracks]
    assert len(set(ids)) == len(ids) and all(len(i) == 40 and int(i, 16) >= 0 for i in ids)
    assert {t.role for t in log.tracks} <= {"lead", "oncoming", "parked"}
    for tr in log.tracks:
        assert tr.states.shape == (log.n, 5) and tr.category.startswith("vehicle.")
    i = 50
    agents = log.agents_at(i)
    assert len(agents) == sum(t.present(i) for t in log.tracks)
    for ag in agents:
        assert ag.z == pytest.approx(ag.height / 2) and ag.vx is not None
    with pytest.raises(ValueError):
        simulate_log(-1, 0)


def test_ego_dynamics_are_the_derivatives_of_the_pose():
    for log in _logs()[:5]:
        h = 1.0 / log.hz
        x, y, yaw = log.ego[:, 0], log.ego[:, 1], np.unwrap(log.ego[:, 3])
        c, s = np.cos(yaw[1:-1]), np.sin(yaw[1:-1])
        vgx, vgy = _central(x, h), _central(y, h)
        agx, agy = (x[2:] - 2 * x[1:-1] + x[:-2]) / h**2, (y[2:] - 2 * y[1:-1] + y[:-2]) / h**2
        e = log.ego[1:-1]
        np.testing.assert_allclose(c * vgx + s * vgy, e[:, 4], atol=0.05)  # vx
        np.testing.assert_allclose(-s * vgx + c * vgy, e[:, 5], atol=0.02)  # vy
        np.testing.assert_allclose(c * agx + s * agy, e[:, 6], atol=0.3)  # ax
        np.testing.assert_allclose(-s * agx + c * agy, e[:, 7], atol=0.3)  # ay
        np.testing.assert_allclose(_central(yaw, h), e[:, 8], atol=0.005)  # yaw rate
        assert np.all(log.ego[:, 4] >= -1e-6) and np.all(log.ego[:, 4] <= 16.5)


def test_initial_speeds_and_traffic_vary_between_logs():
    logs = _logs()
    v0 = np.array([log.ego[0, 4] for log in logs])
    assert v0.min() < 8.0 and v0.max() > 10.0 and np.all((v0 >= 3.5) & (v0 <= 15.5))
    oncoming = [sum(t.role == "oncoming" for t in log.tracks) for log in logs]
    parked = [sum(t.role == "parked" for t in log.tracks) for log in logs]
    assert max(oncoming) >= 2 * max(1, min(oncoming)) and max(parked) > min(parked)


def test_ego_never_collides_and_stays_on_the_drivable_area():
    for log in _logs():
        ego = _boxes(log.ego[:, 0], log.ego[:, 1], log.ego[:, 3], EGO_LENGTH, EGO_WIDTH)  # (N,)
        assert shapely.contains(log.road.drivable_area(), ego).all(), log.name
        for tr in log.tracks:
            present = np.isfinite(tr.states[:, 0])
            st = tr.states[present]
            boxes = _boxes(st[:, 0], st[:, 1], st[:, 2], tr.length, tr.width)
            hit = shapely.intersects(ego[present], boxes)
            assert not hit.any(), f"{log.name}: ego hits {tr.role} {tr.track_id} at {np.nonzero(hit)[0]}"


def test_traffic_boxes_never_overlap_each_other():
    for log in _logs()[:4]:
        for i in range(0, log.n, 5):
            agents = log.agents_at(i)
            boxes = _boxes(
                *(np.array([getattr(a, k) for a in agents]) for k in ("x", "y", "yaw", "length", "width"))
            )
            tree = shapely.STRtree(boxes)
            pairs = tree.query(boxes, predicate="intersects")
            assert np.all(pairs[0] == pairs[1]), f"{log.name} step {i}: overlapping agents"


def test_other_rates_and_durations():
    log = simulate_log(SEED, 3, seconds=4.0, hz=20.0)
    assert log.n == 80 and np.all(np.diff(log.t_us) == 50_000)
    h = 1.0 / log.hz
    x, y, yaw = log.ego[:, 0], log.ego[:, 1], np.unwrap(log.ego[:, 3])
    c, s = np.cos(yaw[1:-1]), np.sin(yaw[1:-1])
    np.testing.assert_allclose(c * _central(x, h) + s * _central(y, h), log.ego[1:-1, 4], atol=0.02)
    for tr in log.tracks:
        assert tr.states.shape == (80, 5) and tr.brake.shape == (80,)


def test_traffic_stays_on_the_road():
    for log in _logs()[:4]:
        area = log.road.drivable_area()
        shapely.prepare(area)
        for tr in log.tracks:
            st = tr.states[np.isfinite(tr.states[:, 0])]
            assert shapely.contains(area, _boxes(st[:, 0], st[:, 1], st[:, 2], tr.length, tr.width)).all()


def test_ego_follows_its_lane_centre():
    for log in _logs()[:5]:
        road, hint = log.road, None
        offsets = []
        for x, y in log.ego[:, :2]:
            s, d = road.project((x, y), hint)
            hint = int(s / road.ds)
            offsets.append(d)
        offsets = np.array(offsets)
        assert np.all(np.abs(offsets + road.lane_width / 2) < 0.45), log.name


def test_lead_brakes_hard_in_some_logs_and_the_ego_reacts():
    braking_logs = 0
    for log in _logs():
        lead = [t for t in log.tracks if t.role == "lead"]
        if not lead:
            continue
        st = lead[0].states
        speed = np.hypot(st[:, 3], st[:, 4])
        accel = _central(speed, 1.0 / log.hz)
        if accel.min() < -3.0:
            braking_logs += 1
            k = int(np.argmin(accel)) + 1
            assert lead[0].brake[k], "brake lights are off while the lead brakes hard"
            assert log.ego[k : k + 40, 6].min() < -1.0, "the ego does not slow down behind a braking lead"
    assert 2 <= braking_logs < N_LOGS
    assert any(not log.lead_brake_events for log in _logs())


def test_lead_recovers_after_braking():
    for log in _logs():
        for start, _decel in log.lead_brake_events:
            lead = next(t for t in log.tracks if t.role == "lead")
            speed = np.hypot(lead.states[:, 3], lead.states[:, 4])
            k = int(start * log.hz)
            k_low = k + int(np.argmin(speed[k : k + 60]))
            if k_low + 50 < log.n:  # 5 s later it is faster again
                assert speed[k_low + 50] > speed[k_low] + 1.0


def test_ego_slows_for_tight_bends():
    peak_ay = 0.0
    for log in _logs():
        ay = np.abs(log.ego[:, 7])
        peak_ay = max(peak_ay, ay.max())
        assert ay.max() < 3.0, log.name
    assert peak_ay > 1.2  # some logs do have bends tight enough to matter


def test_road_curvature_profile():
    lefts = rights = 0
    for log in _logs():
        k = log.road.curvature
        hold = k[1:-1][(k[1:-1] == k[:-2]) & (k[1:-1] == k[2:]) & (k[1:-1] != 0)]  # inside a bend, not a ramp
        radius = 1 / np.abs(hold)
        assert np.all((radius >= MIN_RADIUS - 1e-6) & (radius <= MAX_RADIUS + 1e-6))
        lefts += int((hold > 0).any())
        rights += int((hold < 0).any())
        assert np.any(k == 0.0)  # straights too
        np.testing.assert_allclose(
            np.diff(log.road.heading), 0.5 * (k[1:] + k[:-1]) * log.road.ds, atol=1e-12
        )
        assert np.ptp(log.road.heading) < np.pi  # never turns back on itself
    assert lefts >= 3 and rights >= 3


def test_road_polygons_and_markings():
    road = _log(SEED, 0).road
    area = road.drivable_area()
    assert area.is_valid and area.area == pytest.approx(2 * road.half_width * road.length, rel=0.01)
    lanes = road.lanes()
    assert set(lanes) == {"ego_lane", "oncoming_lane"}
    for lane in lanes.values():
        assert lane.is_valid and area.buffer(1e-6).contains(lane)
        assert lane.area == pytest.approx(road.lane_width * road.length, rel=0.01)
    assert lanes["ego_lane"].intersection(lanes["oncoming_lane"]).area < 1e-6
    marks = road.lane_markings()
    assert set(marks) == {"center", "left_edge", "right_edge"}
    np.testing.assert_allclose(marks["center"], road.centerline, atol=1e-9)
    gap = np.linalg.norm(marks["left_edge"] - marks["right_edge"], axis=1)
    np.testing.assert_allclose(gap, 2 * road.lane_width, rtol=1e-9)
    # the ego lane is on the right of the centre line in the driving direction
    p = road.point(road.length / 2, -road.lane_width / 2)
    assert lanes["ego_lane"].contains(shapely.Point(p))


def test_lane_centerlines_run_in_their_direction_of_travel():
    log = _log(SEED, 2)
    lines = log.road.lane_centerlines()
    lanes = log.road.lanes()
    for name, line in lines.items():
        assert shapely.contains(lanes[name].buffer(1e-6), shapely.points(line)).all()
    ego_step = log.ego[10, :2] - log.ego[0, :2]
    assert np.dot(np.diff(lines["ego_lane"][:2], axis=0)[0], ego_step) > 0
    assert np.dot(np.diff(lines["oncoming_lane"][-2:], axis=0)[0], ego_step) < 0


def test_facts_describe_what_the_camera_sees():
    for log in _logs():
        lead = next((t for t in log.tracks if t.role == "lead"), None)
        for i in (0, log.n // 2):
            f = log.facts_at(i)
            assert f["speed_mps"] == pytest.approx(log.ego[i, 4])
            if lead is None:
                assert f["lead_gap_m"] is None
            else:
                # the gap is along the lane: never shorter than the chord, longer by at most an arc's
                # excess over its chord at the tightest radius, L^3 / (24 R^2)
                centres = np.hypot(*(lead.states[i, :2] - log.ego[i, :2]))
                chord_gap = centres - (EGO_LENGTH + lead.length) / 2
                assert (
                    chord_gap - 0.05 <= f["lead_gap_m"] <= chord_gap + 0.1 + centres**3 / (24 * MIN_RADIUS**2)
                )
            if f["bend_radius_m"] is not None:
                assert MIN_RADIUS - 1e-6 <= abs(f["bend_radius_m"]) <= MAX_RADIUS + 1e-6


def test_logs_of_one_corpus_do_not_overlap():
    areas = [simulate_log(SEED, i, seconds=20.0).road.drivable_area() for i in (0, 1, 15, 16, 17)]
    for i, area in zip((0, 1, 15, 16, 17), areas):
        x0, y0, x1, y1 = area.bounds
        size = region_size(20.0)
        col, row = i % REGION_COLUMNS, i // REGION_COLUMNS
        assert col * size < x0 < x1 < (col + 1) * size and row * size < y0 < y1 < (row + 1) * size
    for a in range(len(areas)):
        for b in range(a + 1, len(areas)):
            assert not areas[a].intersects(areas[b])


# ---------------------------------------------------------------------------------------------
# Rendering


def _straight_log(curvature: float = 0.0, tracks: list[Track] | None = None) -> SynthLog:
    """A hand-made log: 60 m straight, then a constant bend; the ego at s = 50 m in its lane."""
    m = 801
    kappa = np.zeros(m)
    kappa[120:] = curvature
    road = make_road(kappa, 3.5, 2.5, origin=(100.0, -40.0), heading0=0.7)
    s0 = 50.0
    x, y = road.point(s0, -road.lane_width / 2)
    ego = np.zeros((1, 9))
    ego[0, :4] = (x, y, 0.0, float(road.heading_at(s0)))
    return SynthLog("hand", 0, 10.0, np.array([0], dtype=np.int64), ego, tracks or [], road, "test")


def _project(cam, log: SynthLog, pts: np.ndarray) -> np.ndarray:
    """Global points (P, 3) -> pixels (P, 2) by the pinhole model, independently of the renderer."""
    x, y, _, yaw = log.ego[0, :4]
    ex, ey = to_ego_frame(pts[:, 0], pts[:, 1], x, y, yaw)
    ego_pts = np.stack([ex, ey, pts[:, 2], np.ones(len(pts))], -1)
    cam_pts = (np.linalg.inv(cam.sensor2ego) @ ego_pts.T).T[:, :3]
    uvw = (cam.intrinsics @ cam_pts.T).T
    return uvw[:, :2] / uvw[:, 2:]


def test_front_camera_mount():
    cam = front_camera(800, 450)
    assert cam.name == "CAM_FRONT" and (cam.width, cam.height) == (800, 450)
    fx = cam.intrinsics[0, 0]
    assert fx == pytest.approx(400 / np.tan(np.radians(35)))
    np.testing.assert_allclose(cam.intrinsics[:2, 2], [400, 225])
    np.testing.assert_allclose(cam.sensor2ego[:3, 3], [1.0, 0.0, 1.5])
    r = cam.sensor2ego[:3, :3]
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # optical axis = ego forward
    np.testing.assert_allclose(r @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # image right = ego right
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # image down = ego down


def test_box_appears_where_the_pinhole_model_puts_it():
    base = _straight_log()
    road = base.road
    s_box, d_box = 50.0 + 22.0, -road.lane_width / 2 + 0.6
    bx, by = road.point(s_box, d_box)
    yaw = float(road.heading_at(s_box))
    states = np.array([[bx, by, yaw, 0.0, 0.0]])
    car = Track("ab" * 20, "vehicle.car", "lead", 4.5, 1.9, 1.6, states, np.array([False]), (200, 30, 30))
    with_car = _straight_log(tracks=[car])
    cam = front_camera(800, 450)
    diff = np.abs(render(with_car, 0, cam).astype(int) - render(base, 0, cam).astype(int)).sum(-1) > 30
    vs, us = np.nonzero(diff)
    assert len(us) > 500
    # the box's 8 corners by the pinhole model
    c, s = np.cos(yaw), np.sin(yaw)
    corners = []
    for lx in (-2.25, 2.25):
        for ly in (-0.95, 0.95):
            for z in (0.0, 1.6):
                corners.append((bx + c * lx - s * ly, by + s * lx + c * ly, z))
    uv = _project(cam, with_car, np.array(corners))
    assert abs(us.min() - uv[:, 0].min()) <= 2 and abs(us.max() - uv[:, 0].max()) <= 2
    assert abs(vs.min() - uv[:, 1].min()) <= 2 and abs(vs.max() - uv[:, 1].max()) <= 2
    # the rear face's centre pixel shows the car's paint (shaded), not the road
    centre = _project(cam, with_car, np.array([[bx - 2.25 * c, by - 2.25 * s, 0.55]]))[0]
    px = render(with_car, 0, cam)[int(round(centre[1])), int(round(centre[0]))].astype(int)
    assert px[0] > 100 and px[0] > 2 * px[1] and px[0] > 2 * px[2]


def _road_columns(img: np.ndarray, row: int) -> np.ndarray:
    """Columns of asphalt pixels in one image row: grey, darker than the shoulders (haze lightens it)."""
    px = img[row].astype(int)
    grey = px.max(-1) - px.min(-1) <= 8
    mean = px.mean(-1)
    return np.nonzero(grey & (mean >= ASPHALT[0] - 2) & (mean < (ASPHALT[0] + SHOULDER[0]) / 2))[0]


def test_bends_shift_the_road_the_expected_way():
    cam = front_camera(800, 450)
    fx, cy = cam.intrinsics[0, 0], cam.intrinsics[1, 2]
    row = int(round(cy + fx * 1.5 / 25.0))  # ground ~25 m ahead of the camera (into the bend)
    near_row = cam.height - 5
    centres = {}
    for name, k in (("left", 1 / 70), ("straight", 0.0), ("right", -1 / 70)):
        img = render(_straight_log(k), 0, cam)
        cols = _road_columns(img, row)
        assert len(cols) > 20, name
        centres[name] = cols.mean()
        near = _road_columns(img, near_row)
        assert len(near) > 100
    assert centres["left"] < centres["straight"] - 40
    assert centres["right"] > centres["straight"] + 40
    # on the straight the ego lane's centre is the image centre: the asphalt (both lanes) is left of it
    assert centres["straight"] < cam.width / 2


def test_brake_lights_light_up():
    base = _straight_log()
    road = base.road
    bx, by = road.point(62.0, -road.lane_width / 2)
    yaw = float(road.heading_at(62.0))
    cam = front_camera(800, 450)

    def red_pixels(braking: bool) -> int:
        st = np.array([[bx, by, yaw, 0.0, 0.0]])
        tr = Track("cd" * 20, "vehicle.car", "lead", 4.4, 1.85, 1.5, st, np.array([braking]), (225, 225, 228))
        img = render(_straight_log(tracks=[tr]), 0, cam).astype(int)
        return int(((img[..., 0] > 230) & (img[..., 1] < 80) & (img[..., 2] < 80)).sum())

    assert red_pixels(False) == 0 and red_pixels(True) > 50


def test_render_any_camera_and_real_logs():
    log = _log(SEED, 1)
    cam = front_camera(320, 180)
    img = render(log, 10, cam)
    assert img.shape == (180, 320, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, render(log, 10, cam))
    # the sky is at the top, the road at the bottom centre
    assert img[2, :, 2].mean() > img[2, :, 1].mean() > img[2, :, 0].mean()
    assert np.abs(img[-3, 150:170].astype(int) - np.array(ASPHALT)).max() < 40
    back = camera(320, 180, 100.0, "CAM_BACK", yaw_deg=180.0, translation=(-2.0, 0.0, 1.6))
    img_b = render(log, 10, back)
    assert img_b.shape == (180, 320, 3) and not np.array_equal(img_b, img)
    turned = render(log, 10, cam, yaw_offset=0.3)
    assert not np.array_equal(turned, img)


def test_ego_box_constants():
    assert (EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT) == (4.084, 1.85, 1.56)
    assert EGO_FIELDS == ("x", "y", "z", "yaw", "vx", "vy", "ax", "ay", "yaw_rate")


def test_ego_table_is_causal_and_exact_on_a_circle():
    from dawn_data.synth.world import _ego_table

    dt, radius, omega = 0.02, 40.0, 0.25  # 10 m/s on a left-hand circle
    t = np.arange(400) * dt
    pose = np.stack([radius * np.sin(omega * t), radius * (1 - np.cos(omega * t)), omega * t], -1)
    sample = 5 + 5 * np.arange(70)
    table = _ego_table(pose, dt, sample)
    np.testing.assert_allclose(table[:, 4], radius * omega, rtol=1e-4)  # vx
    np.testing.assert_allclose(table[:, 5], 0.0, atol=1e-3)  # vy
    np.testing.assert_allclose(table[:, 7], radius * omega**2, rtol=1e-3)  # centripetal ay
    np.testing.assert_allclose(table[:, 8], omega, rtol=1e-9)  # yaw rate
    rng = np.random.default_rng(0)
    for i in (0, 9, 40):
        changed = pose.copy()
        changed[sample[i] + 1 :] += rng.normal(0, 1.0, changed[sample[i] + 1 :].shape)
        np.testing.assert_array_equal(_ego_table(changed, dt, sample)[: i + 1], table[: i + 1])
