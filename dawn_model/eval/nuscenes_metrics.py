"""nuScenes open-loop planning metrics: L2 error and collision rate in the ST-P3 and UniAD conventions.

Both conventions evaluate 6 future poses at 0.5 s against the recorded ego future and against a
bird's-eye-view occupancy grid of the other agents' ground-truth boxes at each future step. They
differ only in how a horizon t is summarised (the reason published tables disagree):

* ST-P3 (`stp3/...`): the mean over all steps up to t (L2@2s = mean of the steps at 0.5, 1.0, 1.5
  and 2.0 s; the same for the collision rate);
* UniAD (`uniad/...`): the value at t (L2@2s = the error of the 2.0 s pose).

"avg" is the mean of the 1, 2 and 3 s values. Collision rates are percentages. L2 is the planar
distance between planned and recorded (x, y) at each step.

Shared by every mode, as in the reference `PlanningMetric` of ST-P3 and UniAD (one code, two copies):
a grid of +-50 m at 0.5 m (200 x 200 cells) around the anchor pose; the ego box 4.084 m x 1.85 m,
its centre 0.5 m ahead of the planned pose, represented by the 32 cells it covers at the origin and
*translated* by each planned (x, y): the box stays aligned with the anchor heading (`yaw_aware=True`
turns it with each pose, geometric mode only); a step at which the *recorded* ego already collides
(annotation noise, agents passing through the ego) counts as no collision for every method and
still counts in the denominator.

Collision modes (`collision=`):

* geometric (default): the true footprints. A cell is occupied when its centre lies inside a road
  user's oriented box (`scenes.is_agent_category`: vehicles, pedestrians, cyclists; not barriers,
  cones or other static objects); each ego footprint point is read from the cell that contains it;
  points off the grid are free.
* stp3: ST-P3's code, exactly. Boxes of `'vehicle' in name` or `'human' in name` categories
  (NuscenesData.get_birds_eye_view_label) are filled with cv2.fillPoly on corners rounded to cell
  indices, in an [x forward, y left] grid; the footprint cells are offset by pose / 0.5, truncated
  (astype(int32)) and clamped onto the border (evaluate_single_coll).
* uniad: UniAD's code, exactly: the same lookup, vehicle classes only (GenerateOccFlowLabels with
  only_vehicle: car, truck, bus, trailer, construction vehicle, bicycle, motorcycle; not the
  emergency vehicles, which mmdet3d's name mapping leaves out, nor pedestrians), float32 corners in
  the LiDAR frame (x right, y forward): a [forward, right] grid.

The two references round box corners to cell indices ((x + 50) / 0.5: a cell stands for the point
at its lower edge) but read the footprint by truncating (x + 49.75) / 0.5: 0.25 to 0.75 m (half a
cell to one and a half) behind the point, along both axes. Measured with
`benchmarks/nuscenes_collision_offsets.py --phases 64 --step 0.02` (a 4.5 m x 1.9 m car and a 0.7 m
pedestrian at random sub-cell positions, the ego pose swept around them), their collision zone sits
0.49-0.50 m behind the true one and 0.50 m to the side along each grid's lateral axis: ST-P3 counts
lateral cells to the left, UniAD (which negates the LiDAR x twice, i.e. not at all, where ST-P3
negates it once) to the right, so the two zones are mirror images, ST-P3's 0.5 m right of the true
zone and UniAD's 0.5 m left (geometric: within 0.02 m). The rounded corners fill 1.40 times the
cells the geometric mode marks for the car and 2.86 times for the pedestrian; the zones cover 1.03
(car) and 1.05 (pedestrian) times the true overlap area, the geometric mode's 0.85 and 0.77 times
(its 32 points span 3.5 m x 1.5 m).

Not reproduced: the unified schema has one ego reference point (nuScenes: the ego pose, the rear
axle), where the references plan the LiDAR's path; it has no visibility, so ST-P3's filter of
barely visible boxes at the history frames and its rule to draw only agents seen there are left
out; and ST-P3 draws each future frame in that frame's ego frame and warps it to the present with a
nearest-neighbour resampling, where the stp3 mode, like UniAD, draws all of them in the present frame.

Partial futures (`partial_futures=`): "drop" scores the windows with all 6 recorded future poses
(ST-P3 and VAD); "uniad" also scores the windows whose log ends earlier, as UniAD's validation set
does: missing steps add zero L2 and no collision (UniAD fills their occupancy with its ignore value,
so the recorded ego "collides" there) and each window counts in the denominator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np

from dawn_model.eval.scenes import (
    BOX_LENGTH,
    BOX_WIDTH,
    BOX_X,
    BOX_Y,
    BOX_YAW,
    Scene,
    box_corners,
    is_agent_category,
)

EGO_LENGTH = 4.084  # m, the reference's ego box (nuScenes' Renault Zoe)
EGO_WIDTH = 1.85
EGO_CENTER_OFFSET = 0.5  # m the box centre lies ahead of the planned pose
GRID_HALF_EXTENT = 50.0
GRID_RESOLUTION = 0.5
GRID_SIZE = int(round(2 * GRID_HALF_EXTENT / GRID_RESOLUTION))  # 200
NUM_POSES = 6
HORIZONS_S = (1, 2, 3)
POSE_DT = 0.5

COLLISION_MODES = ("geometric", "stp3", "uniad")
PARTIAL_FUTURES = ("drop", "uniad")

# The references' grid constants, float32 as they hold them (torch tensors from `gen_dx_bx` and
# `calculate_birds_eye_view_parameters`, .numpy()'d where numpy code uses them).
REF_RESOLUTION = np.array([GRID_RESOLUTION, GRID_RESOLUTION], dtype=np.float32)
REF_START = np.array([-GRID_HALF_EXTENT + GRID_RESOLUTION / 2] * 2, dtype=np.float32)  # first cell's centre

# UniAD's occupancy draws `vehicle_classes` (car, bus, construction_vehicle, bicycle, motorcycle,
# truck, trailer): the nuScenes categories that mmdet3d's NameMapping sends to those names.
# vehicle.emergency.* has no mapping there and is not drawn.
UNIAD_VEHICLES = frozenset(
    {
        "vehicle.car",
        "vehicle.truck",
        "vehicle.bus.bendy",
        "vehicle.bus.rigid",
        "vehicle.construction",
        "vehicle.trailer",
        "vehicle.bicycle",
        "vehicle.motorcycle",
    }
)
# Road-user categories of sources that do not use nuScenes names (NAVSIM / nuPlan), as the nuScenes
# category they correspond to; nuPlan files cyclists under "bicycle", as nuScenes does (vehicle.bicycle).
NUSCENES_EQUIVALENT = {
    "vehicle": "vehicle.car",
    "bicycle": "vehicle.bicycle",
    "cyclist": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
}


def nuscenes_category(category: str) -> str:
    """The unified schema's category as a nuScenes category name (the references' vocabulary)."""
    name = category.strip().lower()
    return NUSCENES_EQUIVALENT.get(name, name)


def stp3_draws(category: str) -> bool:
    """ST-P3 rasterises vehicles and pedestrians: `'vehicle' in name`, `'human' in name`."""
    name = nuscenes_category(category)
    return "vehicle" in name or "human" in name


def uniad_draws(category: str) -> bool:
    """UniAD rasterises vehicles only (its `only_vehicle=True` occupancy labels)."""
    return nuscenes_category(category) in UNIAD_VEHICLES


AGENT_CLASSES: dict[str, Callable[[str], bool]] = {
    "geometric": is_agent_category,
    "stp3": stp3_draws,
    "uniad": uniad_draws,
}


def check_modes(collision: str, partial_futures: str = "drop") -> None:
    if collision not in COLLISION_MODES:
        raise ValueError(f"unknown collision mode {collision!r}; use one of {', '.join(COLLISION_MODES)}")
    if partial_futures not in PARTIAL_FUTURES:
        raise ValueError(
            f"unknown partial-futures convention {partial_futures!r}; use one of {', '.join(PARTIAL_FUTURES)}"
        )


def cell_centres() -> np.ndarray:
    """(GRID_SIZE,) coordinates of the cell centres along either axis."""
    return -GRID_HALF_EXTENT + GRID_RESOLUTION * (np.arange(GRID_SIZE) + 0.5)


def ego_footprint_points(
    length: float = EGO_LENGTH, width: float = EGO_WIDTH, center_offset: float = EGO_CENTER_OFFSET
) -> np.ndarray:
    """(P, 2) cell centres covered by the ego box at the origin (32 for the reference box)."""
    c = cell_centres()
    xs = c[(c >= -length / 2 + center_offset) & (c <= length / 2 + center_offset)]
    ys = c[(c >= -width / 2) & (c <= width / 2)]
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def rasterize_boxes(
    grid: np.ndarray, batch_idx: np.ndarray, step_idx: np.ndarray, boxes: np.ndarray
) -> np.ndarray:
    """Mark the cells whose centre lies inside each oriented box, in place.

    grid: (B, T, GRID_SIZE, GRID_SIZE) bool, indexed [b, t, ix, iy] (ix along x forward).
    batch_idx, step_idx: (M,) where each box goes; boxes: (M, 5) x, y, yaw, length, width.
    """
    if len(boxes) == 0:
        return grid
    x, y, yaw, length, width = boxes.T
    half_diag = 0.5 * np.hypot(length, width)
    patch = int(np.ceil(2 * half_diag.max() / GRID_RESOLUTION)) + 2  # cells per side of the search patch
    offs = np.arange(patch) - patch // 2
    ix0 = np.floor((x + GRID_HALF_EXTENT) / GRID_RESOLUTION).astype(np.int64)
    iy0 = np.floor((y + GRID_HALF_EXTENT) / GRID_RESOLUTION).astype(np.int64)
    ix = ix0[:, None, None] + offs[None, :, None]  # (M, patch, 1)
    iy = iy0[:, None, None] + offs[None, None, :]  # (M, 1, patch)
    cx = -GRID_HALF_EXTENT + GRID_RESOLUTION * (ix + 0.5) - x[:, None, None]
    cy = -GRID_HALF_EXTENT + GRID_RESOLUTION * (iy + 0.5) - y[:, None, None]
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    lon, lat = c * cx + s * cy, -s * cx + c * cy  # cell centres in each box's frame, (M, patch, patch)
    inside = (np.abs(lon) <= length[:, None, None] / 2) & (np.abs(lat) <= width[:, None, None] / 2)
    inside &= (ix >= 0) & (ix < GRID_SIZE) & (iy >= 0) & (iy < GRID_SIZE)
    m, a, b = np.nonzero(inside)
    grid[batch_idx[m], step_idx[m], ix[m, a, 0], iy[m, 0, b]] = True
    return grid


# ---------------------------------------------------------------------------------------------
# The references' grid (collision modes "stp3" and "uniad")


def reference_corner_cells(corners: np.ndarray, reference: str) -> np.ndarray:
    """(M, 4, 2) box corners in the anchor frame (x forward, y left) -> (M, 4, 2) int32 cv2 points.

    ST-P3 (`NuscenesData._get_poly_region_in_image`): corners in the ego frame, float64, rounded
    to the cell index (x, y), then swapped so that cv2's (column, row) = (y, x): grid[x, y].
    UniAD (`GenerateOccFlowLabels.__call__`): corners in the LiDAR frame (x right, y forward) as
    mmdet3d's float32 boxes, rounded and used as they are: (column, row) = (right, forward).
    Both round half to even (np.round).
    """
    if reference == "stp3":
        pts = np.round((corners - REF_START + REF_RESOLUTION / 2.0) / REF_RESOLUTION).astype(np.int32)
        return np.ascontiguousarray(pts[..., ::-1])
    if reference == "uniad":
        lidar = np.stack([-corners[..., 1], corners[..., 0]], axis=-1).astype(np.float32)
        return np.round((lidar - REF_START + REF_RESOLUTION / 2.0) / REF_RESOLUTION).astype(np.int32)
    raise ValueError(f"no reference grid for collision mode {reference!r}")


def rasterize_reference(
    grid: np.ndarray, batch_idx: np.ndarray, step_idx: np.ndarray, boxes: np.ndarray, reference: str
) -> np.ndarray:
    """cv2.fillPoly each box's rounded corners into grid[b, t] as the reference does, in place.

    grid: (B, T, GRID_SIZE, GRID_SIZE) uint8 in the reference's layout (ST-P3: [x forward, y left],
    UniAD: [forward, right]); boxes: (M, 5) x, y, yaw, length, width in the anchor frame.
    """
    if len(boxes) == 0:
        return grid
    corners = box_corners(boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3], boxes[:, 4])  # (M, 4, 2)
    pts = reference_corner_cells(corners, reference)
    for m in range(len(pts)):
        cv2.fillPoly(grid[batch_idx[m], step_idx[m]], [pts[m]], 1)
    return grid


def reference_footprint_cells(
    length: float = EGO_LENGTH, width: float = EGO_WIDTH, center_offset: float = EGO_CENTER_OFFSET
) -> np.ndarray:
    """(P, 2) int (row, column) cells of the ego box at the origin, as `evaluate_single_coll` finds them.

    The box corners (forward, lateral) are shifted by the first cell's centre and divided by the
    resolution; skimage.draw.polygon then takes the integer points inside (their boundary included).
    For the 4.084 m x 1.85 m box these are rows 97..104 and columns 98..101: 32 cells.
    """
    lo = (np.array([-length / 2 + center_offset, -width / 2]) - REF_START) / REF_RESOLUTION
    hi = (np.array([length / 2 + center_offset, width / 2]) - REF_START) / REF_RESOLUTION
    rows = np.arange(np.ceil(lo[0]), np.floor(hi[0]) + 1).astype(np.int64)
    cols = np.arange(np.ceil(lo[1]), np.floor(hi[1]) + 1).astype(np.int64)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], axis=1)


def reference_collisions(traj: np.ndarray, occupancy: np.ndarray, reference: str) -> np.ndarray:
    """(B, T) bool: the reference's box collision of poses (x forward, y left) with its grid.

    Both references take LiDAR-frame poses (x right, y forward). ST-P3's `evaluate_coll` negates x
    once: (left, forward), swapped to (forward, left), which indexes its [x, y] grid. UniAD negates
    it twice (`update` and `evaluate_coll`): swapped to (forward, right), its [forward, right] grid.
    Each footprint cell is offset by pose / resolution, truncated (astype(int32)) and clipped onto
    the grid: off-grid points read the border cells.
    """
    if reference == "stp3":
        a, b = traj[..., 0], traj[..., 1]
    elif reference == "uniad":
        a, b = traj[..., 0], -traj[..., 1]
    else:
        raise ValueError(f"no reference grid for collision mode {reference!r}")
    rc = reference_footprint_cells()  # (P, 2)
    r = (a / REF_RESOLUTION[0])[..., None] + rc[:, 0]  # (B, T, P)
    c = (b / REF_RESOLUTION[1])[..., None] + rc[:, 1]
    r = np.clip(r.astype(np.int32), 0, GRID_SIZE - 1)
    c = np.clip(c.astype(np.int32), 0, GRID_SIZE - 1)
    B, T = traj.shape[:2]
    bi = np.arange(B)[:, None, None]
    ti = np.arange(T)[None, :, None]
    return occupancy[bi, ti, r, c].any(axis=-1)


# ---------------------------------------------------------------------------------------------
# Occupancy of the scenes' boxes, recorded futures


def valid_steps(scene: Scene, num_poses: int = NUM_POSES) -> int:
    """Future steps 1..num_poses the window has a recorded pose and boxes for (fewer where its log ends)."""
    finite = np.isfinite(scene.future[:num_poses, :2]).all(axis=1)
    n = int(np.argmin(finite)) if not finite.all() else len(finite)
    return min(n, len(scene.agents) - 1)


def recorded_futures(scenes: Sequence[Scene], num_poses: int = NUM_POSES) -> tuple[np.ndarray, np.ndarray]:
    """(B, num_poses, 3) recorded poses, zero where missing (UniAD: sdc_planning) and (B, num_poses) valid."""
    gt = np.zeros((len(scenes), num_poses, 3))
    valid = np.zeros((len(scenes), num_poses), dtype=bool)
    for b, scene in enumerate(scenes):
        n = valid_steps(scene, num_poses)
        gt[b, :n] = scene.future[:n]
        valid[b, :n] = True
    return gt, valid


def occupancy_from_scenes(
    scenes: Sequence[Scene],
    num_poses: int = NUM_POSES,
    include: Callable[[str], bool] | None = None,
    collision: str = "geometric",
) -> np.ndarray:
    """(B, num_poses, GRID_SIZE, GRID_SIZE) occupancy of the agents' boxes at future steps 1..num_poses.

    geometric: bool, cells whose centre is inside a road user's box (`include` overrides the
    classes); stp3 / uniad: uint8, the reference's classes and cv2 rasterisation in its layout.
    Steps past a window's recorded future stay empty (`valid_steps` tells which they are).
    """
    check_modes(collision)
    include = include or AGENT_CLASSES[collision]
    dtype = bool if collision == "geometric" else np.uint8
    grid = np.zeros((len(scenes), num_poses, GRID_SIZE, GRID_SIZE), dtype=dtype)
    bi, ti, rows = [], [], []
    for b, scene in enumerate(scenes):
        for t in range(valid_steps(scene, num_poses)):
            boxes = scene.agents[t + 1]
            keep = np.array([include(str(c)) for c in boxes.category], dtype=bool)
            if keep.any():
                sel = boxes.box[keep][:, [BOX_X, BOX_Y, BOX_YAW, BOX_LENGTH, BOX_WIDTH]]
                rows.append(sel)
                bi.append(np.full(len(sel), b))
                ti.append(np.full(len(sel), t))
    if rows:
        args = (grid, np.concatenate(bi), np.concatenate(ti), np.concatenate(rows))
        if collision == "geometric":
            rasterize_boxes(*args)
        else:
            rasterize_reference(*args, reference=collision)
    return grid


def box_collisions(
    traj: np.ndarray, occupancy: np.ndarray, yaw_aware: bool = False, footprint: np.ndarray | None = None
) -> np.ndarray:
    """(B, T) bool: the ego footprint at each planned pose overlaps an occupied cell.

    traj: (B, T, 2) or (B, T, 3) poses (x, y[, yaw]); yaw is needed when `yaw_aware`.
    occupancy: (B, T, GRID_SIZE, GRID_SIZE).
    """
    pts = ego_footprint_points() if footprint is None else footprint  # (P, 2)
    xy = traj[..., None, :2]  # (B, T, 1, 2)
    if yaw_aware:
        if traj.shape[-1] < 3:
            raise ValueError("yaw-aware collision checking needs (x, y, yaw) poses")
        c, s = np.cos(traj[..., 2])[..., None], np.sin(traj[..., 2])[..., None]
        px = xy[..., 0] + c * pts[:, 0] - s * pts[:, 1]
        py = xy[..., 1] + s * pts[:, 0] + c * pts[:, 1]
    else:
        px = xy[..., 0] + pts[:, 0]
        py = xy[..., 1] + pts[:, 1]
    ix = np.floor((px + GRID_HALF_EXTENT) / GRID_RESOLUTION).astype(np.int64)  # (B, T, P)
    iy = np.floor((py + GRID_HALF_EXTENT) / GRID_RESOLUTION).astype(np.int64)
    valid = (ix >= 0) & (ix < GRID_SIZE) & (iy >= 0) & (iy < GRID_SIZE)
    B, T = traj.shape[:2]
    b = np.broadcast_to(np.arange(B)[:, None, None], ix.shape)
    t = np.broadcast_to(np.arange(T)[None, :, None], ix.shape)
    hit = np.zeros(ix.shape, dtype=bool)
    hit[valid] = occupancy[b[valid], t[valid], ix[valid], iy[valid]]
    return hit.any(axis=-1)


def l2_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(B, T) planar distance between planned and recorded positions."""
    return np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)


class PlanningMetric:
    """Accumulates L2 and collisions over batches; `compute` gives both conventions.

    >>> metric = PlanningMetric(collision="uniad")
    >>> metric.update(pred, gt, occupancy, valid)   # (B, 6, 3), (B, 6, 3), (B, 6, 200, 200), (B, 6)
    >>> metric.compute()["uniad/L2@3s"]
    """

    def __init__(
        self, num_poses: int = NUM_POSES, yaw_aware: bool = False, collision: str = "geometric"
    ) -> None:
        check_modes(collision)
        if yaw_aware and collision != "geometric":
            raise ValueError(f"the {collision} reference ignores the planned yaw; yaw_aware needs geometric")
        self.num_poses = num_poses
        self.yaw_aware = yaw_aware
        self.collision = collision
        self.l2_sum = np.zeros(num_poses)
        self.collision_sum = np.zeros(num_poses)
        self.excluded_sum = np.zeros(num_poses)
        self.missing_sum = np.zeros(num_poses)
        self.total = 0

    def collisions(self, traj: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
        """(B, T) bool: the ego box at each pose overlaps an occupied cell, in this metric's mode."""
        if self.collision == "geometric":
            return box_collisions(traj, occupancy, self.yaw_aware)
        return reference_collisions(traj, occupancy, self.collision)

    def update(
        self, pred: np.ndarray, gt: np.ndarray, occupancy: np.ndarray, valid: np.ndarray | None = None
    ) -> None:
        """pred, gt: (B, T, 2|3) poses; occupancy: (B, T, GRID_SIZE, GRID_SIZE) at the same steps.

        valid: (B, T) bool, False at steps past the recorded future (UniAD's masked steps): they
        add zero L2 and no collision, and still count in the denominator.
        """
        pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
        if pred.shape[:2] != gt.shape[:2] or pred.shape[1] != self.num_poses:
            raise ValueError(f"expected (B, {self.num_poses}, 2|3) poses, got {pred.shape} and {gt.shape}")
        if occupancy.shape != (pred.shape[0], self.num_poses, GRID_SIZE, GRID_SIZE):
            raise ValueError(f"occupancy has shape {occupancy.shape}")
        valid = np.ones(pred.shape[:2], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if valid.shape != pred.shape[:2]:
            raise ValueError(f"valid has shape {valid.shape}, expected {pred.shape[:2]}")
        recorded_collides = self.collisions(gt, occupancy) & valid
        collides = self.collisions(pred, occupancy) & ~recorded_collides & valid
        l2 = np.where(valid, l2_errors(pred, gt), 0.0)
        # one sample after the other, as the references' metrics are updated (batch 1): the same sums
        self.l2_sum = np.cumsum(np.concatenate([self.l2_sum[None], l2]), axis=0)[-1]
        self.collision_sum += collides.sum(axis=0)
        self.excluded_sum += recorded_collides.sum(axis=0)
        self.missing_sum += (~valid).sum(axis=0)
        self.total += pred.shape[0]

    def per_step(self) -> tuple[np.ndarray, np.ndarray]:
        """(T,) mean L2 (m) and collision rate (fraction) at each step."""
        if self.total == 0:
            raise ValueError("no samples")
        return self.l2_sum / self.total, self.collision_sum / self.total

    def compute(self) -> dict[str, float]:
        l2, col = self.per_step()
        out: dict[str, float] = {}
        horizons = [h for h in HORIZONS_S if int(round(h / POSE_DT)) <= self.num_poses]
        for name, summarise in (("stp3", lambda v, n: v[:n].mean()), ("uniad", lambda v, n: v[n - 1])):
            l2_h = [float(summarise(l2, int(round(h / POSE_DT)))) for h in horizons]
            col_h = [100.0 * float(summarise(col, int(round(h / POSE_DT)))) for h in horizons]
            for h, v in zip(horizons, l2_h):
                out[f"{name}/L2@{h}s"] = v
            out[f"{name}/L2@avg"] = float(np.mean(l2_h))
            for h, v in zip(horizons, col_h):
                out[f"{name}/Col@{h}s"] = v
            out[f"{name}/Col@avg"] = float(np.mean(col_h))
        out["samples"] = float(self.total)
        out["excluded_steps"] = float(self.excluded_sum.sum())
        out["missing_steps"] = float(self.missing_sum.sum())
        return out


def samples_kept(scenes: Sequence[Scene], num_poses: int = NUM_POSES) -> dict[str, int]:
    """Windows each partial-futures convention scores: drop keeps those with all num_poses steps."""
    full = sum(valid_steps(s, num_poses) >= num_poses for s in scenes)
    return {"drop": int(full), "uniad": len(scenes)}


def evaluate_nuscenes(
    pred: np.ndarray,
    scenes: Sequence[Scene],
    yaw_aware: bool = False,
    chunk: int = 128,
    collision: str = "geometric",
    partial_futures: str = "drop",
) -> dict[str, float]:
    """Both conventions for planned trajectories (B, >= 6, 2|3) of `scenes` (same order).

    partial_futures: "drop" scores the windows with all 6 recorded future poses (ST-P3, VAD);
    "uniad" scores every window, its missing steps masked (UniAD).
    """
    check_modes(collision, partial_futures)
    pred = np.asarray(pred, dtype=np.float64)
    if len(pred) != len(scenes):
        raise ValueError(f"{len(pred)} trajectories for {len(scenes)} scenes")
    keep = [
        i
        for i, s in enumerate(scenes)
        if partial_futures == "uniad" or valid_steps(s, NUM_POSES) >= NUM_POSES
    ]
    if not keep:
        raise ValueError(f"no window has {NUM_POSES} recorded future poses")
    metric = PlanningMetric(NUM_POSES, yaw_aware, collision)
    for start in range(0, len(keep), chunk):
        idx = keep[start : start + chunk]
        part = [scenes[i] for i in idx]
        gt, valid = recorded_futures(part, NUM_POSES)
        occupancy = occupancy_from_scenes(part, NUM_POSES, collision=collision)
        metric.update(pred[idx, :NUM_POSES], gt, occupancy, valid)
    return metric.compute()


def collision_columns(row: dict[str, float]) -> list[str]:
    """The keys of a result row that depend on the collision mode."""
    return [k for k in row if "/Col@" in k or k == "excluded_steps"]


def evaluate_nuscenes_modes(
    pred: np.ndarray,
    scenes: Sequence[Scene],
    collisions: Sequence[str] = ("geometric",),
    partial_futures: str = "drop",
    chunk: int = 128,
) -> dict[str, float]:
    """`evaluate_nuscenes` under several collision modes side by side.

    The first mode's collision rates keep their plain names ("uniad/Col@3s"); each further mode's
    are added as "uniad/Col@3s [MODE]". L2 does not depend on the mode.
    """
    if not collisions:
        raise ValueError("no collision mode given")
    out = evaluate_nuscenes(
        pred, scenes, chunk=chunk, collision=collisions[0], partial_futures=partial_futures
    )
    for mode in collisions[1:]:
        row = evaluate_nuscenes(pred, scenes, chunk=chunk, collision=mode, partial_futures=partial_futures)
        out.update({f"{k} [{mode}]": row[k] for k in collision_columns(row)})
    return out
