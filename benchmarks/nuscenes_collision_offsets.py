"""Where each nuScenes collision mode puts the collision zone of a box, against the true one.

One agent box (a car, 4.5 m x 1.9 m, and a pedestrian, 0.7 m x 0.7 m, both aligned with the ego)
is rasterised by each mode at random sub-cell positions; the planned ego pose sweeps a fine grid
around it and each mode's lookup says where the ego collides. The zone is the set of agent-minus-ego
offsets that collide; the true zone is where the two boxes overlap. Printed per mode: the zone's
centroid offset from the true one (forward, left; metres), its area against the true area, and the
cells the box marks on the grid against the geometric mode's.

    python benchmarks/nuscenes_collision_offsets.py [--phases 24] [--step 0.05]
"""

from __future__ import annotations

import argparse

import numpy as np

from dawn_model.eval import nuscenes_metrics as nm

BOXES = {"car": (4.5, 1.9), "pedestrian": (0.7, 0.7)}


def zone(mode: str, centre: np.ndarray, size: tuple[float, float], rel: np.ndarray) -> tuple[np.ndarray, int]:
    """(N,) bool: the ego at centre - rel collides with the box at `centre`; and the cells the box marks."""
    box = np.array([[centre[0], centre[1], 0.0, *size]])
    if mode == "geometric":
        grid = nm.rasterize_boxes(
            np.zeros((1, 1, nm.GRID_SIZE, nm.GRID_SIZE), bool), np.array([0]), np.array([0]), box
        )
    else:
        grid = np.zeros((1, 1, nm.GRID_SIZE, nm.GRID_SIZE), np.uint8)
        nm.rasterize_reference(grid, np.array([0]), np.array([0]), box, mode)
    poses = np.zeros((1, len(rel), 2))
    poses[0] = centre - rel
    occupancy = np.broadcast_to(grid, (1, len(rel), nm.GRID_SIZE, nm.GRID_SIZE))
    return nm.PlanningMetric(collision=mode).collisions(poses, occupancy)[0], int(grid.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phases", type=int, default=24, help="random sub-cell positions of the box")
    parser.add_argument("--step", type=float, default=0.05, help="spacing of the swept ego poses (m)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{args.phases} box positions, ego poses every {args.step} m; offsets: agent minus ego (m)")
    print(
        "| box | mode | zone centroid vs true: forward | left | zone area / true | cells marked / geometric |"
    )
    print("|---|---|---:|---:|---:|---:|")
    for name, (length, width) in BOXES.items():
        # the true zone: |dx - 0.5| <= (4.084 + l) / 2, |dy| <= (1.85 + w) / 2 (the ego box sits 0.5 m ahead)
        hx, hy = (nm.EGO_LENGTH + length) / 2, (nm.EGO_WIDTH + width) / 2
        xs = np.arange(nm.EGO_CENTER_OFFSET - hx - 1.5, nm.EGO_CENTER_OFFSET + hx + 1.5, args.step)
        ys = np.arange(-hy - 1.5, hy + 1.5, args.step)
        rel = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        true = (np.abs(rel[:, 0] - nm.EGO_CENTER_OFFSET) <= hx) & (np.abs(rel[:, 1]) <= hy)
        true_centroid = rel[true].mean(axis=0)
        stats: dict[str, list] = {m: [] for m in nm.COLLISION_MODES}
        for _ in range(args.phases):
            centre = np.array([10.0, 3.0]) + rng.uniform(0, nm.GRID_RESOLUTION, 2)
            for mode in nm.COLLISION_MODES:
                hit, cells = zone(mode, centre, (length, width), rel)
                stats[mode].append((*(rel[hit].mean(axis=0) - true_centroid), hit.sum() / true.sum(), cells))
        geometric_cells = np.mean([s[3] for s in stats["geometric"]])
        for mode in nm.COLLISION_MODES:
            fwd, left, area, cells = np.mean(stats[mode], axis=0)
            print(
                f"| {name} | {mode} | {fwd:+.2f} | {left:+.2f} | {area:.2f} | {cells / geometric_cells:.2f} |"
            )


if __name__ == "__main__":
    main()
