"""The vision-gap benchmark's split of light windows by what the anchor shows."""

from __future__ import annotations

import dataclasses

import numpy as np

from dawn_model.eval.scenes import Boxes, Scene
from tests.fixtures.benchmark_scripts import load_benchmark

bench = load_benchmark("vision_gap")


def _scene(speed: float, lights: list[list[float]]) -> Scene:
    return Scene(
        window_id="log/00003",
        log_id="log",
        anchor_frame=3,
        dt=0.5,
        history=np.zeros((4, 3)),
        future=np.zeros((8, 3)),
        velocity=np.array([speed, 0.0]),
        acceleration=np.zeros(2),
        yaw_rate=0.0,
        command=1,
        agents=[Boxes.empty()],
        maps={},
        route=np.zeros((1, 3)),
        speeds=np.full(12, speed),
        family="light",
        lights=np.asarray(lights, dtype=np.float64).reshape(-1, 5),
    )


def test_light_phase_reads_the_nearest_stop_line_ahead_and_whether_the_ego_waits() -> None:
    behind_red = [-4.0, -1.7, 1.0, 0.0, 0.0]
    assert bench.light_phase(_scene(0.0, [[8.0, -1.7, 1.0, 0.0, 0.0], behind_red])) == "red, waiting"
    assert bench.light_phase(_scene(9.0, [[40.0, -1.7, 0.0, 1.0, 0.0]])) == "flashing green, moving"
    assert bench.light_phase(_scene(9.0, [[30.0, -1.7, 0.0, 0.0, 1.0]])) == "amber, moving"
    # the nearer of two lines ahead decides; one far to the side (another road) does not count
    two = [[90.0, -1.7, 1.0, 0.0, 0.0], [25.0, -1.7, 0.0, 0.0, 0.0], [10.0, 30.0, 1.0, 0.0, 0.0]]
    assert bench.light_phase(_scene(7.0, two)) == "steady green, moving"
    assert bench.light_phase(_scene(7.0, [behind_red])) == "none ahead"
    empty = dataclasses.replace(_scene(7.0, []), lights=np.empty((0, 5)))
    assert bench.light_phase(empty) == "none ahead"
    unknown = [[np.nan, np.nan, 1.0, 0.0, 0.0]]  # a light whose stop line the source does not give
    assert bench.light_phase(_scene(7.0, unknown)) == "none ahead"


def test_first_logs_keeps_whole_logs_in_log_order() -> None:
    scenes = [
        dataclasses.replace(_scene(5.0, []), log_id=log, window_id=f"{log}/{k}")
        for log in ("2018.06.26.10", "2018.06.26.08", "2018.06.26.09")
        for k in range(3)
    ]
    kept = bench.first_logs(scenes, 2)
    assert sorted({s.log_id for s in kept}) == ["2018.06.26.08", "2018.06.26.09"]
    assert len(kept) == 6
    assert [s.window_id for s in bench.first_logs(scenes, 3)] == [s.window_id for s in scenes]
