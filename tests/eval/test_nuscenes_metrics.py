"""nuScenes open-loop metrics on hand-computed cases: footprint, rasterisation, collisions beside /
through a parked box, the recorded-ego exclusion, yaw-aware footprints, L2 in both conventions."""

from __future__ import annotations

import numpy as np
import pytest

from dawn_model.eval import nuscenes_metrics as nm
from dawn_model.eval.scenes import Scene
from tests.fixtures.scenes import boxes, scene


def grid_with(boxes: list[tuple[float, float, float, float, float]], steps: int = 6) -> np.ndarray:
    """(1, steps, 200, 200) occupancy with the same boxes (x, y, yaw, length, width) at every step."""
    grid = np.zeros((1, steps, nm.GRID_SIZE, nm.GRID_SIZE), dtype=bool)
    rows = np.array([b for _ in range(steps) for b in boxes], dtype=np.float64)
    t = np.repeat(np.arange(steps), len(boxes))
    return nm.rasterize_boxes(grid, np.zeros(len(rows), dtype=np.int64), t, rows)


def straight(xs: list[float], y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return np.array([[x, y, yaw] for x in xs], dtype=np.float64)


def cell(v: float) -> int:
    return int(np.floor((v + nm.GRID_HALF_EXTENT) / nm.GRID_RESOLUTION))


def test_ego_footprint_is_the_32_cell_centres_of_the_reference_box():
    pts = nm.ego_footprint_points()
    assert pts.shape == (32, 2)
    # 4.084 m long, centre 0.5 m ahead: x in [-1.542, 2.542]; 1.85 m wide: y in [-0.925, 0.925]
    np.testing.assert_allclose(np.unique(pts[:, 0]), np.arange(-1.25, 2.26, 0.5))
    np.testing.assert_allclose(np.unique(pts[:, 1]), [-0.75, -0.25, 0.25, 0.75])


def test_rasterize_marks_cells_whose_centre_is_inside_the_oriented_box():
    grid = grid_with([(10.0, 0.0, 0.0, 4.0, 2.0)], steps=1)[0, 0]
    ix, iy = np.nonzero(grid)
    assert len(ix) == 8 * 4  # centres 8.25 .. 11.75 along x, -0.75 .. 0.75 along y
    assert (ix.min(), ix.max()) == (cell(8.25), cell(11.75))
    assert (iy.min(), iy.max()) == (cell(-0.75), cell(0.75))
    turned = grid_with([(10.0, 0.0, np.pi / 2, 4.0, 2.0)], steps=1)[0, 0]
    ix, iy = np.nonzero(turned)
    assert len(ix) == 32 and (ix.min(), ix.max()) == (cell(9.25), cell(10.75))
    assert (iy.min(), iy.max()) == (cell(-1.75), cell(1.75))
    # boxes partly outside the grid are cut, not wrapped
    edge = grid_with([(49.5, 0.0, 0.0, 4.0, 2.0)], steps=1)[0, 0]
    assert np.nonzero(edge)[0].min() == cell(47.75) and edge.sum() == 5 * 4


PARKED = (10.0, 0.0, 0.0, 4.0, 2.0)  # a 4 m x 2 m box parked on the path, its rear at x = 8 m
THROUGH = straight([2, 4, 6, 8, 10, 12])  # the ego's front reaches x = 8.54 m at the 3rd pose
BESIDE = straight([2, 4, 6, 8, 10, 12], y=2.0)  # lateral gap 2 - 1 - 0.925 = 0.075 m


def test_trajectory_through_a_parked_box_collides_from_the_third_pose():
    occ = grid_with([PARKED])
    hits = nm.box_collisions(THROUGH[None], occ)
    np.testing.assert_array_equal(hits[0], [False, False, True, True, True, True])


def test_trajectory_beside_a_parked_box_does_not_collide():
    occ = grid_with([PARKED])
    assert not nm.box_collisions(BESIDE[None], occ).any()
    # 0.5 m closer and the footprint overlaps it
    assert nm.box_collisions(straight([10.0] * 6, y=1.5)[None], occ).all()


def test_collision_rates_in_both_conventions():
    occ = np.concatenate([grid_with([PARKED]), grid_with([PARKED])])
    metric = nm.PlanningMetric()
    metric.update(np.stack([THROUGH, BESIDE]), np.stack([BESIDE, BESIDE]), occ)
    out = metric.compute()
    # per step over the 2 samples: [0, 0, 0.5, 0.5, 0.5, 0.5]
    assert out["uniad/Col@1s"] == pytest.approx(0.0)
    assert out["uniad/Col@2s"] == pytest.approx(50.0)
    assert out["uniad/Col@3s"] == pytest.approx(50.0)
    assert out["uniad/Col@avg"] == pytest.approx(100.0 / 3)
    assert out["stp3/Col@1s"] == pytest.approx(0.0)
    assert out["stp3/Col@2s"] == pytest.approx(25.0)  # mean of 0, 0, 50, 50
    assert out["stp3/Col@3s"] == pytest.approx(100.0 / 3)  # mean of 0, 0, 50, 50, 50, 50
    assert out["samples"] == 2 and out["excluded_steps"] == 0


def test_steps_where_the_recorded_ego_collides_are_excluded():
    occ = grid_with([PARKED])
    metric = nm.PlanningMetric()
    metric.update(THROUGH[None], THROUGH[None], occ)  # the recorded ego drives through the box too
    out = metric.compute()
    assert out["excluded_steps"] == 4
    assert out["uniad/Col@3s"] == 0.0 and out["stp3/Col@avg"] == 0.0
    # a second box that only the plan reaches is still counted, at the steps not excluded
    occ2 = grid_with([PARKED, (4.0, 6.0, 0.0, 4.0, 2.0)])
    plan = THROUGH.copy()
    plan[1] = [4.0, 6.0, 0.0]
    metric = nm.PlanningMetric()
    metric.update(plan[None], THROUGH[None], occ2)
    out = metric.compute()
    assert out["uniad/Col@1s"] == pytest.approx(100.0) and out["uniad/Col@2s"] == 0.0
    assert out["stp3/Col@1s"] == pytest.approx(50.0)


def test_yaw_aware_footprint_turns_with_the_pose():
    occ = grid_with([(0.1, 2.6, 0.0, 0.9, 0.9)])  # a small box left of the ego, beside its footprint
    turned = np.zeros((1, 6, 3))
    turned[..., 2] = np.pi / 2  # standing at the origin, facing left
    assert not nm.box_collisions(turned, occ).any()  # the reference ignores the yaw
    assert nm.box_collisions(turned, occ, yaw_aware=True).all()
    with pytest.raises(ValueError):
        nm.box_collisions(turned[..., :2], occ, yaw_aware=True)


def test_l2_in_both_conventions():
    gt = straight([1, 2, 3, 4, 5, 6])
    a = gt.copy()
    a[:, 1] += [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]  # lateral errors growing by 0.1 m per step
    b = gt.copy()
    b[:, 0] += 0.3
    b[:, 1] += 0.4  # a constant 0.5 m error
    metric = nm.PlanningMetric()
    metric.update(np.stack([a, b]), np.stack([gt, gt]), np.zeros((2, 6, 200, 200), dtype=bool))
    out = metric.compute()
    # per-step means: 0.30, 0.35, 0.40, 0.45, 0.50, 0.55
    assert out["uniad/L2@1s"] == pytest.approx(0.35)
    assert out["uniad/L2@2s"] == pytest.approx(0.45)
    assert out["uniad/L2@3s"] == pytest.approx(0.55)
    assert out["uniad/L2@avg"] == pytest.approx(0.45)
    assert out["stp3/L2@1s"] == pytest.approx(0.325)
    assert out["stp3/L2@2s"] == pytest.approx(0.375)
    assert out["stp3/L2@3s"] == pytest.approx(0.425)
    assert out["stp3/L2@avg"] == pytest.approx(0.375)


def scene_with_boxes(future: np.ndarray, rows: list[tuple[str, str, tuple]]) -> Scene:
    """A window whose boxes (track, category, (x, y, yaw, length, width)) stand still at every frame."""
    return scene(future, [boxes(rows)] * (len(future) + 1))


def test_evaluate_from_scenes_draws_road_users_only():
    car = [("car", "vehicle.car", PARKED)]
    barrier = [("b", "movable_object.barrier", PARKED)]
    scenes = [scene_with_boxes(BESIDE, car), scene_with_boxes(BESIDE, barrier)]
    occ = nm.occupancy_from_scenes(scenes)
    assert occ.shape == (2, 6, 200, 200) and occ[0].sum() == 6 * 32 and not occ[1].any()
    out = nm.evaluate_nuscenes(np.stack([THROUGH, THROUGH]), scenes, chunk=1)
    assert out["uniad/Col@3s"] == pytest.approx(50.0)  # the car is hit, the barrier is not drawn
    assert out["uniad/L2@1s"] == pytest.approx(2.0)
    with pytest.raises(ValueError):
        nm.evaluate_nuscenes(np.stack([THROUGH]), scenes)


@pytest.mark.parametrize(
    "category,geometric,stp3,uniad",
    [
        ("vehicle.car", True, True, True),
        ("vehicle.bus.rigid", True, True, True),
        ("vehicle.bicycle", True, True, True),
        ("vehicle.emergency.police", True, True, False),  # no mmdet3d class: UniAD does not draw it
        ("human.pedestrian.adult", True, True, False),
        ("human.pedestrian.stroller", True, True, False),
        ("animal", False, False, False),
        ("movable_object.barrier", False, False, False),
        ("static_object.bicycle_rack", False, False, False),
        ("vehicle", True, True, True),  # NAVSIM / nuPlan names
        ("bicycle", True, True, True),
        ("pedestrian", True, True, False),
        ("traffic_cone", False, False, False),
        ("generic_object", False, False, False),
    ],
)
def test_each_mode_draws_its_reference_classes(category, geometric, stp3, uniad):
    assert [nm.AGENT_CLASSES[m](category) for m in nm.COLLISION_MODES] == [geometric, stp3, uniad]


def test_reference_rasterisation_marks_the_rounded_corners_cells():
    # a 4 m x 2 m box at x = 10: corners x 8 .. 12 -> cells 116 .. 124, y -1 .. 1 -> 98 .. 102, ends included
    for mode, (rows, cols) in {"stp3": ((116, 124), (98, 102)), "uniad": ((116, 124), (98, 102))}.items():
        grid = np.zeros((1, 1, 200, 200), dtype=np.uint8)
        nm.rasterize_reference(grid, np.array([0]), np.array([0]), np.array([PARKED]), mode)
        r, c = np.nonzero(grid[0, 0])
        assert grid.sum() == 45 and (r.min(), r.max()) == rows and (c.min(), c.max()) == cols
    # off-centre to the left (y = +3): ST-P3's columns run to the left, UniAD's to the right
    left = (10.0, 3.0, 0.0, 4.0, 2.0)
    for mode, cols in {"stp3": (104, 108), "uniad": (92, 96)}.items():
        grid = np.zeros((1, 1, 200, 200), dtype=np.uint8)
        nm.rasterize_reference(grid, np.array([0]), np.array([0]), np.array([left]), mode)
        c = np.nonzero(grid[0, 0])[1]
        assert (c.min(), c.max()) == cols


def test_reference_lookup_truncates_and_clamps():
    occ = np.zeros((1, 6, 200, 200), dtype=np.uint8)
    occ[0, :, 0, :] = 1  # the rearmost row of cells
    far_back = np.zeros((1, 6, 3))
    far_back[0, :, 0] = -80.0  # off the grid: the references clamp onto the border row
    assert nm.reference_collisions(far_back, occ, "uniad").all()
    assert not nm.box_collisions(far_back, occ.astype(bool)).any()  # geometric: off-grid is free
    # cell 120 stands for x = 10.0 in the rasteriser (vertex 2 (x + 50)); the lookup reads it from a
    # footprint point p with int(2 (p + 49.75)) = 120, p in [10.25, 10.75): 0.25-0.75 m ahead of it.
    # The front point is p = x + 2.25, the rear one x - 1.25: the plan hits for x in [8, 12).
    occ = np.zeros((1, 6, 200, 200), dtype=np.uint8)
    occ[0, :, 120, 98:102] = 1
    poses = np.zeros((1, 6, 3))
    poses[0, :, 0] = [7.99, 8.0, 8.49, 11.99, 12.0, 7.0]
    np.testing.assert_array_equal(nm.reference_collisions(poses, occ, "stp3")[0], [0, 1, 1, 1, 0, 0])


def partial_scene(n_future: int, boxes: list[tuple[str, str, tuple]]) -> Scene:
    """A window recorded BESIDE the car whose log ends n_future frames after the anchor (NaN rows past it)."""
    future = np.full((6, 3), np.nan)
    future[:n_future] = BESIDE[:n_future]
    scene = scene_with_boxes(future, boxes)
    scene.agents = scene.agents[: n_future + 1]
    return scene


def test_partial_futures_drop_or_are_masked():
    car = [("car", "vehicle.car", PARKED)]
    scenes = [partial_scene(6, car), partial_scene(3, car), partial_scene(0, car)]
    assert [nm.valid_steps(s) for s in scenes] == [6, 3, 0]
    assert nm.samples_kept(scenes) == {"drop": 1, "uniad": 3}
    plan = np.stack([THROUGH] * 3)  # 2 m right of the recorded path, through the car from step 3
    drop = nm.evaluate_nuscenes(plan, scenes, partial_futures="drop")
    uniad = nm.evaluate_nuscenes(plan, scenes, partial_futures="uniad")
    assert drop["samples"] == 1 and uniad["samples"] == 3 and uniad["missing_steps"] == 3 + 6
    assert drop["missing_steps"] == 0 and drop["uniad/L2@1s"] == pytest.approx(2.0)
    # missing steps add zero L2 and every kept window counts in the denominator
    assert uniad["uniad/L2@1s"] == pytest.approx(2 * 2.0 / 3)  # step 2: two windows recorded
    assert uniad["uniad/L2@3s"] == pytest.approx(2.0 / 3)  # step 6: one
    assert drop["uniad/Col@2s"] == pytest.approx(100.0) and drop["uniad/Col@3s"] == pytest.approx(100.0)
    # per step over the 3 windows: 0, 0, 2/3 (step 3 is recorded in two), 1/3, 1/3, 1/3
    assert uniad["uniad/Col@1s"] == 0.0
    assert uniad["uniad/Col@2s"] == pytest.approx(100.0 / 3)
    assert uniad["stp3/Col@2s"] == pytest.approx(25.0)
    with pytest.raises(ValueError, match="6 recorded future poses"):
        nm.evaluate_nuscenes(plan[1:], scenes[1:], partial_futures="drop")


def test_modes_side_by_side_and_bad_modes():
    scenes = [scene_with_boxes(BESIDE, [("car", "vehicle.car", PARKED)])]
    out = nm.evaluate_nuscenes_modes(THROUGH[None], scenes, ("geometric", "uniad"))
    assert out["uniad/Col@3s"] == 100.0 and "uniad/Col@3s [uniad]" in out and "uniad/L2@3s [uniad]" not in out
    geometric = nm.evaluate_nuscenes(THROUGH[None], scenes)
    assert {k: out[k] for k in geometric} == geometric
    with pytest.raises(ValueError, match="collision mode"):
        nm.evaluate_nuscenes(THROUGH[None], scenes, collision="vad")
    with pytest.raises(ValueError, match="partial-futures"):
        nm.evaluate_nuscenes(THROUGH[None], scenes, partial_futures="keep")
    with pytest.raises(ValueError, match="yaw"):
        nm.PlanningMetric(yaw_aware=True, collision="stp3")


def test_nuscenes_report_names_the_modes_and_the_windows_kept(tmp_path):
    from dawn_model.eval import report

    car = [("car", "vehicle.car", PARKED)]
    scenes = [partial_scene(6, car), partial_scene(6, car), partial_scene(2, car)]
    plans = {"through": np.stack([THROUGH] * 3), "beside": np.stack([BESIDE] * 3)}
    results = {
        k: nm.evaluate_nuscenes_modes(p, scenes, ("geometric", "uniad"), "uniad") for k, p in plans.items()
    }
    kwargs = report.nuscenes_report(results, scenes, ["3 windows"], ("geometric", "uniad"), "uniad")
    _, md = report.write_report(results, tmp_path / "r", **kwargs)
    payload = report.read_report(tmp_path / "r.json")
    assert payload["meta"]["samples_kept"] == {"drop": 2, "uniad": 3}
    assert payload["meta"]["collision"] == ["geometric", "uniad"]
    assert (
        payload["title"]
        == "nuScenes open-loop planning (collision: geometric, uniad; partial futures: uniad)"
    )
    assert "uniad/Col@3s [uniad]" in payload["columns"] and "uniad/Col@3s" in payload["columns"]
    head = md.read_text().splitlines()[2].split(" | ")
    assert "uniad/Col@3s [geometric]" in head and "uniad/Col@3s [uniad]" in head and "uniad/L2@3s" in head
    notes = payload["notes"]
    assert notes[0] == "3 windows" and any("uniad keeps all: 3" in n and "3 of 3" in n for n in notes)
    assert sum(n.startswith("Collision mode ") for n in notes) == 2
    single = report.nuscenes_report(results, scenes)
    assert single["labels"] == {} and "[uniad]" not in " ".join(single["columns"])
