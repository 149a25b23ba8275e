"""The reference-exact collision modes against ports of ST-P3's and UniAD's own code.

The ports below follow the references line by line (file and lines cited; ST-P3 at commit 6b11e13 of
OpenDriveLab/ST-P3, UniAD at commit dd161b2 of OpenDriveLab/UniAD), with torch, cv2 and
skimage.draw.polygon as they use them. What the ports take as given, and why:

* boxes arrive as their four ground corners in the reference's frame (the harness computes them with
  `scenes.box_corners` and turns them into the reference's axes); the nuScenes devkit (ST-P3) and
  mmdet3d (UniAD) compute the same four corners from their box classes, in another order, which
  cv2.fillPoly does not depend on (`test_fillpoly_does_not_depend_on_the_corner_order`);
* poses are LiDAR-frame (x right, y forward), as both references take them;
* the Metric states are plain float64 tensors (the references' pytorch_lightning states are float32)
  and the summaries are taken in numpy, so that the comparison tests the logic, not float32 sums;
* ST-P3 draws each future frame in that frame's own ego frame and warps it to the present with
  `cumulative_warp_features_reverse`; the port, like the "stp3" mode, draws them in the present frame.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from skimage.draw import polygon

from dawn_model.eval import nuscenes_metrics as nm
from dawn_model.eval.scenes import Scene, box_corners
from tests.fixtures.scenes import boxes, scene

SEEDS = range(20)

# ---------------------------------------------------------------------------------------------
# Shared by both references


def gen_dx_bx(xbound, ybound, zbound):
    # ST-P3 stp3/utils/tools.py:176-181; UniAD occ_head_plugin/utils.py:37-42
    dx = torch.Tensor([row[2] for row in [xbound, ybound, zbound]])
    bx = torch.Tensor([row[0] + row[2] / 2.0 for row in [xbound, ybound, zbound]])
    nx = torch.LongTensor([(row[1] - row[0]) / row[2] for row in [xbound, ybound, zbound]])
    return dx, bx, nx


def calculate_birds_eye_view_parameters(x_bounds, y_bounds, z_bounds):
    # ST-P3 stp3/utils/geometry.py:40-59; UniAD occ_head_plugin/utils.py:13-34
    bev_resolution = torch.tensor([row[2] for row in [x_bounds, y_bounds, z_bounds]])
    bev_start_position = torch.tensor([row[0] + row[2] / 2.0 for row in [x_bounds, y_bounds, z_bounds]])
    bev_dimension = torch.tensor(
        [(row[1] - row[0]) / row[2] for row in [x_bounds, y_bounds, z_bounds]], dtype=torch.long
    )
    return bev_resolution, bev_start_position, bev_dimension


X_BOUND, Y_BOUND, Z_BOUND = [-50.0, 50.0, 0.5], [-50.0, 50.0, 0.5], [-10.0, 10.0, 20.0]


def bev_parameters() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(resolution, start position, dimension) as both label pipelines hold them (.numpy()'d tensors)."""
    res, start, dim = calculate_birds_eye_view_parameters(X_BOUND, Y_BOUND, Z_BOUND)
    return res.numpy(), start.numpy(), dim.numpy()


class PlanningMetricPort:
    """ST-P3 stp3/metrics.py:263-396 = UniAD planning_head_plugin/planning_metrics.py:15-148.

    The two files share everything but `update` and `compute_L2` (UniAD negates x first and masks
    L2), which the subclasses below hold.
    """

    def __init__(self, n_future: int) -> None:
        dx, bx, _ = gen_dx_bx(X_BOUND, Y_BOUND, Z_BOUND)
        self.dx, self.bx = dx[:2], bx[:2]
        _, _, self.bev_dimension = calculate_birds_eye_view_parameters(X_BOUND, Y_BOUND, Z_BOUND)
        self.bev_dimension = self.bev_dimension.numpy()
        self.W, self.H = 1.85, 4.084  # ST-P3 config.py:78-79 EGO.WIDTH / HEIGHT; UniAD lines 32-33
        self.n_future = n_future
        self.obj_col = torch.zeros(n_future, dtype=torch.float64)
        self.obj_box_col = torch.zeros(n_future, dtype=torch.float64)
        self.L2 = torch.zeros(n_future, dtype=torch.float64)
        self.total = torch.tensor(0)

    def evaluate_single_coll(self, traj, segmentation):
        # ST-P3 metrics.py:292-331, UniAD planning_metrics.py:43-82
        pts = np.array(
            [
                [-self.H / 2.0 + 0.5, self.W / 2.0],
                [self.H / 2.0 + 0.5, self.W / 2.0],
                [self.H / 2.0 + 0.5, -self.W / 2.0],
                [-self.H / 2.0 + 0.5, -self.W / 2.0],
            ]
        )
        pts = (pts - self.bx.cpu().numpy()) / (self.dx.cpu().numpy())
        pts[:, [0, 1]] = pts[:, [1, 0]]
        rr, cc = polygon(pts[:, 1], pts[:, 0])
        rc = np.concatenate([rr[:, None], cc[:, None]], axis=-1)

        n_future, _ = traj.shape
        trajs = traj.view(n_future, 1, 2)
        trajs[:, :, [0, 1]] = trajs[:, :, [1, 0]]  # can also change original tensor
        trajs = trajs / self.dx
        trajs = trajs.cpu().numpy() + rc  # (n_future, 32, 2)

        r = trajs[:, :, 0].astype(np.int32)
        r = np.clip(r, 0, self.bev_dimension[0] - 1)

        c = trajs[:, :, 1].astype(np.int32)
        c = np.clip(c, 0, self.bev_dimension[1] - 1)

        collision = np.full(n_future, False)
        for t in range(n_future):
            rr = r[t]
            cc = c[t]
            I = np.logical_and(
                np.logical_and(rr >= 0, rr < self.bev_dimension[0]),
                np.logical_and(cc >= 0, cc < self.bev_dimension[1]),
            )
            collision[t] = np.any(segmentation[t, rr[I], cc[I]].cpu().numpy())
        return torch.from_numpy(collision).to(device=traj.device)

    def evaluate_coll(self, trajs, gt_trajs, segmentation):
        # ST-P3 metrics.py:333-366, UniAD planning_metrics.py:84-117
        B, n_future, _ = trajs.shape
        trajs = trajs * torch.tensor([-1, 1], device=trajs.device)
        gt_trajs = gt_trajs * torch.tensor([-1, 1], device=gt_trajs.device)

        obj_coll_sum = torch.zeros(n_future, device=segmentation.device)
        obj_box_coll_sum = torch.zeros(n_future, device=segmentation.device)

        for i in range(B):
            gt_box_coll = self.evaluate_single_coll(gt_trajs[i], segmentation[i])

            xx, yy = trajs[i, :, 0], trajs[i, :, 1]
            yi = ((yy - self.bx[0]) / self.dx[0]).long()
            xi = ((xx - self.bx[1]) / self.dx[1]).long()

            m1 = torch.logical_and(
                torch.logical_and(yi >= 0, yi < self.bev_dimension[0]),
                torch.logical_and(xi >= 0, xi < self.bev_dimension[1]),
            )
            m1 = torch.logical_and(m1, torch.logical_not(gt_box_coll))

            ti = torch.arange(n_future)
            obj_coll_sum[ti[m1]] += segmentation[i, ti[m1], yi[m1], xi[m1]].long()

            m2 = torch.logical_not(gt_box_coll)
            box_coll = self.evaluate_single_coll(trajs[i], segmentation[i])
            obj_box_coll_sum[ti[m2]] += (box_coll[ti[m2]]).long()

        return obj_coll_sum, obj_box_coll_sum

    def compute(self):
        # ST-P3 metrics.py:391-396, UniAD planning_metrics.py:143-148
        return {
            "obj_col": self.obj_col / self.total,
            "obj_box_col": self.obj_box_col / self.total,
            "L2": self.L2 / self.total,
        }


class Stp3PlanningMetric(PlanningMetricPort):
    def update(self, trajs, gt_trajs, segmentation):
        # ST-P3 metrics.py:368-389
        assert trajs.shape == gt_trajs.shape
        L2 = torch.sqrt(((trajs[:, :, :2] - gt_trajs[:, :, :2]) ** 2).sum(dim=-1))  # compute_L2
        obj_coll_sum, obj_box_coll_sum = self.evaluate_coll(trajs[:, :, :2], gt_trajs[:, :, :2], segmentation)
        self.obj_col += obj_coll_sum
        self.obj_box_col += obj_box_coll_sum
        self.L2 += L2.sum(dim=0)
        self.total += len(trajs)


class UniadPlanningMetric(PlanningMetricPort):
    def update(self, trajs, gt_trajs, gt_trajs_mask, segmentation):
        # UniAD planning_metrics.py:119-141
        assert trajs.shape == gt_trajs.shape
        trajs[..., 0] = -trajs[..., 0]
        gt_trajs[..., 0] = -gt_trajs[..., 0]
        L2 = torch.sqrt((((trajs[:, :, :2] - gt_trajs[:, :, :2]) ** 2) * gt_trajs_mask).sum(dim=-1))
        obj_coll_sum, obj_box_coll_sum = self.evaluate_coll(trajs[:, :, :2], gt_trajs[:, :, :2], segmentation)
        self.obj_col += obj_coll_sum
        self.obj_box_col += obj_box_coll_sum
        self.L2 += L2.sum(dim=0)
        self.total += len(trajs)


def summary(l2: np.ndarray, col: np.ndarray) -> dict[str, float]:
    """Per-step L2 and collision rates -> the table values, as UniAD prints them
    (nuscenes_e2e_dataset.py:1036-1041: "stp3" takes value[: i + 1].mean(), "uniad" value[i]) at
    1, 2, 3 s (steps 2, 4, 6), collisions in percent; ST-P3's evaluate.py:135-166 gives the same
    "stp3" values from metrics of 2, 4 and 6 steps."""
    out = {}
    for name, take in (("stp3", lambda v, i: v[: i + 1].mean()), ("uniad", lambda v, i: v[i])):
        l2_h = [float(take(l2, 2 * h - 1)) for h in (1, 2, 3)]
        col_h = [100.0 * float(take(col, 2 * h - 1)) for h in (1, 2, 3)]
        for h, v in zip((1, 2, 3), l2_h):
            out[f"{name}/L2@{h}s"] = v
        out[f"{name}/L2@avg"] = float(np.mean(l2_h))
        for h, v in zip((1, 2, 3), col_h):
            out[f"{name}/Col@{h}s"] = v
        out[f"{name}/Col@avg"] = float(np.mean(col_h))
    return out


def lidar(poses: np.ndarray) -> np.ndarray:
    """Anchor-frame (x forward, y left) -> LiDAR axes (x right, y forward), both references' input."""
    return np.stack([-poses[..., 1], poses[..., 0]], axis=-1)


# ---------------------------------------------------------------------------------------------
# ST-P3


class Stp3Labels:
    """stp3/datas/NuscenesData.py:303-348: vehicles and pedestrians drawn with cv2.fillPoly."""

    def __init__(self) -> None:
        self.bev_resolution, self.bev_start_position, self.bev_dimension = bev_parameters()

    def get_birds_eye_view_label(self, annotations):
        """annotations: (category_name, (4, 2) ground corners in the ego frame) of one frame."""
        segmentation = np.zeros((self.bev_dimension[0], self.bev_dimension[1]))
        pedestrian = np.zeros((self.bev_dimension[0], self.bev_dimension[1]))
        for category_name, corners in annotations:
            if "vehicle" in category_name:
                poly_region = self._get_poly_region_in_image(corners)
                cv2.fillPoly(segmentation, [poly_region], 1.0)
            elif "human" in category_name:
                poly_region = self._get_poly_region_in_image(corners)
                cv2.fillPoly(pedestrian, [poly_region], 1.0)
        return segmentation, pedestrian

    def _get_poly_region_in_image(self, pts):
        # lines 343-345; `pts = box.bottom_corners()[:2].T` is the given corners
        pts = np.round(
            (pts - self.bev_start_position[:2] + self.bev_resolution[:2] / 2.0) / self.bev_resolution[:2]
        ).astype(np.int32)
        pts[:, [1, 0]] = pts[:, [0, 1]]
        return pts


def stp3_reference(cases: list[dict]) -> tuple[dict[str, float], int]:
    """ST-P3's evaluate.py:70-73, 121-137, 162-166 on the cases it keeps (6 future frames: get_indices)."""
    labels = Stp3Labels()
    metrics = [Stp3PlanningMetric(2 * (i + 1)) for i in range(3)]
    kept = [c for c in cases if c["n_future"] >= 6]  # NuscenesData.get_indices, lines 124-148
    for case in kept:
        seg, ped = zip(
            *[
                labels.get_birds_eye_view_label(
                    [(nm.nuscenes_category(cat), box_corners(*box[:5])) for cat, box in case["agents"][t + 1]]
                )
                for t in range(6)
            ]
        )
        occupancy = torch.logical_or(
            torch.from_numpy(np.stack(seg)).long(), torch.from_numpy(np.stack(ped)).long()
        )[None]  # evaluate.py:133-134, (1, 6, 200, 200)
        gt_trajectory = np.zeros((7, 3))  # NuscenesData.get_gt_trajectory: row 0 is the present pose
        gt_trajectory[1:] = np.column_stack([lidar(case["gt"][:, :2]), case["gt"][:, 2]])
        gt_trajectory = torch.from_numpy(gt_trajectory)[None]
        final_traj = torch.from_numpy(np.column_stack([lidar(case["pred"][:, :2]), case["pred"][:, 2]]))[None]
        for i in range(3):
            cur_time = (i + 1) * 2
            metrics[i].update(
                final_traj[:, :cur_time], gt_trajectory[:, 1 : cur_time + 1], occupancy[:, :cur_time]
            )
    last = metrics[2].compute()  # the 6-step metric holds every step; the shorter ones agree with it
    for m in metrics[:2]:
        np.testing.assert_array_equal(
            m.compute()["obj_box_col"].numpy(), last["obj_box_col"][: m.n_future].numpy()
        )
    return summary(last["L2"].numpy(), last["obj_box_col"].numpy()), len(kept)


# ---------------------------------------------------------------------------------------------
# UniAD

# mmdet3d NuScenesDataset.NameMapping, applied by tools/data_converter/uniad_nuscenes_converter.py:332-336
NAME_MAPPING = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
CLASSES = [  # projects/configs/stage2_e2e/base_e2e.py:15-26
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
]  # fmt: skip


class UniadOccLabels:
    """projects/mmdet3d_plugin/datasets/pipelines/occflow_label.py:10-43, 76-160 (segmentation only),
    with only_vehicle=True, filter_invisible=False (base_e2e.py:560-561)."""

    def __init__(self) -> None:
        self.bev_resolution, self.bev_start_position, self.bev_dimension = bev_parameters()
        self.ignore_index = 255
        nusc_classes = ["car", "truck", "construction_vehicle", "bus", "trailer",
                        "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone"]  # fmt: skip
        vehicle_classes = ["car", "bus", "construction_vehicle", "bicycle", "motorcycle", "truck", "trailer"]
        self.vehicle_cls_ids = np.array([nusc_classes.index(cls_name) for cls_name in vehicle_classes])
        self.filter_cls_ids = self.vehicle_cls_ids

    def __call__(self, frames):
        """frames: per frame (current, then future) None (no such frame) or (labels, (N, 4, 2) float32
        corners in the LiDAR frame, `ref_bboxes_3d.corners[:, [0, 3, 7, 4], :2]`)."""
        segmentations = []
        for frame in frames:
            if frame is None:
                segmentation = np.ones((self.bev_dimension[1], self.bev_dimension[0])) * self.ignore_index
            else:
                gt_labels_3d, bbox_corners = frame
                segmentation = np.zeros((self.bev_dimension[1], self.bev_dimension[0]))
                vehicle_mask = np.isin(gt_labels_3d, self.filter_cls_ids)
                bbox_corners = bbox_corners[vehicle_mask]
                if len(bbox_corners) > 0:
                    bbox_corners = np.round(
                        (bbox_corners - self.bev_start_position[:2] + self.bev_resolution[:2] / 2.0)
                        / self.bev_resolution[:2]
                    ).astype(np.int32)
                    for index in range(len(bbox_corners)):
                        cv2.fillPoly(segmentation, [bbox_corners[index]], 1.0)
            segmentations.append(segmentation)
        return torch.from_numpy(np.stack(segmentations, axis=0)).long()


def uniad_label(category: str) -> int:
    # nuscenes_e2e_dataset.py:689-696: names outside CLASSES get -1
    name = NAME_MAPPING.get(category, category)
    return CLASSES.index(name) if name in CLASSES else -1


def uniad_reference(cases: list[dict], partial_futures: str) -> tuple[dict[str, float], int]:
    """UniAD's test.py:77, 102, 163 on every case (its val set keeps partial futures), or on the
    cases with 6 future frames for the "drop" convention."""
    labels = UniadOccLabels()
    metric = UniadPlanningMetric(6)
    kept = [c for c in cases if partial_futures == "uniad" or c["n_future"] >= 6]
    for case in kept:
        n = case["n_future"]
        frames = []
        for k in range(7):  # the current frame and 6 future ones (occ_n_future_plan = 6)
            if k > n:
                frames.append(None)
                continue
            cats = [nm.nuscenes_category(cat) for cat, _ in case["agents"][k]]
            corners = np.array([lidar(box_corners(*box[:5])) for _, box in case["agents"][k]]).reshape(
                -1, 4, 2
            )
            frames.append((np.array([uniad_label(c) for c in cats]), corners.astype(np.float32)))
        segmentation = [labels(frames)[None]]  # per sample of the batch: (1, 7, 200, 200)
        # trajectory_api.py:262-270: zeros past the last valid step, mask (1, 6, 2)
        planning_all = np.zeros((1, 6, 3))
        planning_mask_all = np.zeros((1, 6, 2))
        if n > 0:
            planning_all[:, :n, :2] = lidar(case["gt"][:n, :2])
            planning_mask_all[:, :n, :] = 1
        sdc_planning = [torch.from_numpy(planning_all)[None]]  # (1, 1, 6, 3) per sample, as collated
        sdc_planning_mask = [torch.from_numpy(planning_mask_all)[None]]
        pred_sdc_traj = torch.from_numpy(lidar(case["pred"][:, :2]))[None]  # (1, 6, 2)
        # test.py:102
        metric.update(
            pred_sdc_traj[:, :6, :2],
            sdc_planning[0][0, :, :6, :2],
            sdc_planning_mask[0][0, :, :6, :2],
            segmentation[0][:, [1, 2, 3, 4, 5, 6]],
        )
    out = metric.compute()
    return summary(out["L2"].numpy(), out["obj_box_col"].numpy()), len(kept)


# ---------------------------------------------------------------------------------------------
# Random cases

NUSCENES_CATEGORIES = [
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack",
    "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer",
    "vehicle.truck",
]  # fmt: skip
NUPLAN_CATEGORIES = [
    "vehicle",
    "pedestrian",
    "bicycle",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
]
EGO_BACK, EGO_FRONT, EGO_HALF_W = -4.084 / 2 + 0.5, 4.084 / 2 + 0.5, 1.85 / 2


def box_size(rng: np.random.Generator, category: str) -> tuple[float, float]:
    name = nm.nuscenes_category(category)
    if "human" in name or name == "animal":
        return rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0)
    if name in ("vehicle.bicycle", "vehicle.motorcycle"):
        return rng.uniform(1.5, 2.3), rng.uniform(0.5, 0.9)
    if name.startswith("vehicle."):
        return rng.uniform(3.5, 12.0), rng.uniform(1.6, 2.9)
    return rng.uniform(0.3, 3.0), rng.uniform(0.3, 1.5)


def touching_box(rng: np.random.Generator, pose: np.ndarray, category: str) -> np.ndarray:
    """A box whose nearest side is 0.05-0.5 m from the ego footprint at `pose` (anchor-aligned, as the
    references place it), on a random side, at a random yaw."""
    length, width = box_size(rng, category)
    yaw = rng.uniform(-np.pi, np.pi)
    gap = rng.uniform(0.05, 0.5)
    side = rng.integers(4)
    normal = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])[side]
    u, v = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    reach = length / 2 * abs(normal @ u) + width / 2 * abs(
        normal @ v
    )  # the box's half extent along the normal
    edge = (EGO_FRONT, EGO_BACK, EGO_HALF_W, -EGO_HALF_W)[side]
    centre = pose[:2].copy()
    if side < 2:
        centre[0] += edge + normal[0] * (gap + reach)
        centre[1] += rng.uniform(-EGO_HALF_W, EGO_HALF_W)
    else:
        centre[1] += edge + normal[1] * (gap + reach)
        centre[0] += rng.uniform(EGO_BACK, EGO_FRONT)
    return np.array([centre[0], centre[1], yaw, length, width])


def random_case(rng: np.random.Generator) -> dict:
    """One window: recorded and planned 6 poses, boxes at the anchor and each recorded future frame."""
    n_future = 6 if rng.random() < 0.65 else int(rng.integers(0, 6))
    speed = rng.uniform(17.0, 35.0) if rng.random() < 0.15 else rng.uniform(0.0, 15.0)  # fast: off the grid
    yaw_rate = rng.uniform(-0.5, 0.5)
    t = 0.5 * np.arange(1, 7)
    heading = yaw_rate * t
    step = speed * 0.5 * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    gt = np.column_stack([np.cumsum(step, axis=0), heading])
    pred = gt + rng.normal(0.0, rng.uniform(0.1, 2.0), gt.shape)
    if rng.random() < 0.1:  # a plan that leaves the grid behind or to the side
        pred[:, int(rng.integers(2))] += rng.choice([-1.0, 1.0]) * rng.uniform(45.0, 70.0)
    if rng.random() < 0.1:  # poses exactly on cell boundaries
        pred[:, :2] = np.round(pred[:, :2] * 4) / 4
    categories = NUSCENES_CATEGORIES + NUPLAN_CATEGORIES
    agents = []
    for k in range(n_future + 1):
        frame = []
        for _ in range(int(rng.integers(3, 12))):
            cat = str(rng.choice(categories))
            length, width = box_size(rng, cat)
            xy = (
                rng.uniform(-65.0, 65.0, 2)
                if rng.random() < 0.3
                else gt[max(k - 1, 0), :2] + rng.normal(0, 8, 2)
            )
            frame.append((cat, np.array([*xy, rng.uniform(-np.pi, np.pi), length, width])))
        if k > 0:
            for plan in (gt, pred):  # boxes touching the ego at this step, along either trajectory
                cat = str(rng.choice(categories))
                frame.append((cat, touching_box(rng, plan[k - 1], cat)))
            if rng.random() < 0.3:  # an axis-aligned box with its corners on quarter-cell multiples
                cat = str(rng.choice(categories))
                xy = (
                    np.round(gt[k - 1, :2] * 4) / 4
                    + np.array([rng.integers(-8, 9), rng.integers(-8, 9)]) * 0.25
                )
                frame.append((cat, np.array([*xy, 0.0, 4.5, 1.5])))
        agents.append(frame)
    return {"n_future": n_future, "gt": gt, "pred": pred, "agents": agents}


def scene_of(case: dict, i: int) -> Scene:
    """The case as the evaluation sees a window whose log may end early: NaN future rows past it."""
    future = np.full((6, 3), np.nan)
    future[: case["n_future"]] = case["gt"][: case["n_future"]]
    frames = [boxes([(f"a{j}", c, b) for j, (c, b) in enumerate(frame)]) for frame in case["agents"]]
    return scene(future, frames, window_id=f"log/{i:05d}")


def random_cases(seed: int, n: int = 40) -> tuple[list[dict], list[Scene], np.ndarray]:
    rng = np.random.default_rng(seed)
    cases = [random_case(rng) for _ in range(n)]
    return cases, [scene_of(c, i) for i, c in enumerate(cases)], np.stack([c["pred"] for c in cases])


# ---------------------------------------------------------------------------------------------
# Tests


def assert_same(expected: dict[str, float], out: dict[str, float]) -> None:
    """Collision rates equal to the last bit; L2 to 1e-14 relative: torch's float64 sqrt (the
    references' compute_L2) and numpy's differ by one ulp on some inputs, the squared sums do not."""
    for key, value in expected.items():
        if "/Col@" in key:
            assert out[key] == value, key
        else:
            np.testing.assert_allclose(out[key], value, rtol=1e-14, atol=0, err_msg=key)


@pytest.mark.parametrize("seed", SEEDS)
def test_stp3_mode_equals_the_stp3_code(seed):
    cases, scenes, pred = random_cases(seed)
    expected, kept = stp3_reference(cases)
    out = nm.evaluate_nuscenes(pred, scenes, collision="stp3", partial_futures="drop")
    assert out["samples"] == kept
    assert_same({k: v for k, v in expected.items() if k.startswith("stp3/")}, out)  # ST-P3's convention
    assert out["stp3/Col@avg"] > 0  # the cases do collide


@pytest.mark.parametrize("partial_futures", ["uniad", "drop"])
@pytest.mark.parametrize("seed", SEEDS)
def test_uniad_mode_equals_the_uniad_code(seed, partial_futures):
    cases, scenes, pred = random_cases(seed)
    expected, kept = uniad_reference(cases, partial_futures)
    out = nm.evaluate_nuscenes(pred, scenes, collision="uniad", partial_futures=partial_futures)
    assert out["samples"] == kept
    assert_same(expected, out)  # UniAD prints both conventions
    assert out["uniad/Col@avg"] > 0


def test_the_cases_exercise_what_the_modes_differ_in():
    """Off-grid poses, partial futures and boxes 0.05-0.5 m from the ego are present, and the
    three modes disagree on them (else the equality tests above would prove little)."""
    cases, scenes, pred = random_cases(0, n=200)
    assert any(c["n_future"] < 6 for c in cases) and any(c["n_future"] == 0 for c in cases)
    assert (np.abs(pred[..., :2]) > 50).any(axis=-1).any()
    gt, valid = nm.recorded_futures(scenes)
    hits = {}
    for mode in nm.COLLISION_MODES:
        occupancy = nm.occupancy_from_scenes(scenes, collision=mode)
        hits[mode] = nm.PlanningMetric(collision=mode).collisions(pred, occupancy) & valid
    for a, b in (("geometric", "stp3"), ("geometric", "uniad"), ("stp3", "uniad")):
        assert (hits[a] != hits[b]).sum() >= 10, (a, b)
    rows = {m: nm.evaluate_nuscenes(pred, scenes, collision=m, partial_futures="uniad") for m in hits}
    assert rows["geometric"]["uniad/L2@3s"] == rows["uniad"]["uniad/L2@3s"]  # L2 ignores the mode
    kept = nm.samples_kept(scenes)
    assert kept == {"drop": sum(c["n_future"] == 6 for c in cases), "uniad": 200}


def test_fillpoly_does_not_depend_on_the_corner_order():
    rng = np.random.default_rng(1)
    for _ in range(300):
        box = np.array([*rng.uniform(-40, 40, 2), rng.uniform(-np.pi, np.pi), *rng.uniform(0.3, 12, 2)])
        pts = nm.reference_corner_cells(box_corners(*box)[None], "uniad")[0]
        ref = np.zeros((200, 200), np.uint8)
        cv2.fillPoly(ref, [pts], 1)
        for k in range(4):
            for d in (1, -1):
                grid = np.zeros((200, 200), np.uint8)
                cv2.fillPoly(grid, [np.ascontiguousarray(np.roll(pts[::d], k, axis=0))], 1)
                np.testing.assert_array_equal(grid, ref)


def test_reference_footprint_is_the_skimage_polygon():
    metric = PlanningMetricPort(6)
    pts = np.array([[-metric.H / 2 + 0.5, metric.W / 2], [metric.H / 2 + 0.5, -metric.W / 2]])
    pts = (pts - metric.bx.numpy()) / metric.dx.numpy()
    rr, cc = polygon(
        [pts[0, 0], pts[1, 0], pts[1, 0], pts[0, 0]], [pts[0, 1], pts[0, 1], pts[1, 1], pts[1, 1]]
    )
    ours = nm.reference_footprint_cells()
    assert sorted(map(tuple, ours)) == sorted(zip(rr.tolist(), cc.tolist()))
    assert len(ours) == 32
