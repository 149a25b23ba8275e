"""`WindowDataset`: the unified dataset's sliding windows as a PyTorch map-style dataset.

>>> from dawn_data.window_dataset import WindowDataset, WindowLoader
>>> ds = WindowDataset("data/navsim", history=4, future=12, split="train")
>>> item = ds[0]
>>> item["clip"].shape, item["future_poses"].shape      # (4, 256, 512, 3) uint8, (12, 3) float32
>>> loader = WindowLoader(ds, batch_size=8, shuffle=True, num_workers=2)

Item i is window i of the index `windows-hH-fF-sS` (built by `dawn-data index`), as a dict of tensors.
Everything geometric is in the anchor frame's ego coordinates (x forward, y left, metres; yaw
counter-clockwise, radians); the anchor is the window's last history frame.

Fields (shape, dtype):

- `clip` (T, H, W, 3) uint8: front-camera frames at the `clip` offsets (RGB, as stored).
- `ego_status` (E + 3 P,) float32: `ego_features` at the anchor, then P past poses (oldest first);
  NaN where the source has no value.
- `command` () int64: driving command at the anchor: 0 left, 1 straight, 2 right, 3 unknown.
- `history_poses` (Th, 3) float32: ego (x, y, yaw) at the `history_poses` offsets; the anchor's is 0.
- `future_poses` (Tf, 3) float32: ego (x, y, yaw) at the `future_poses` offsets: the planning target.
- `agents` (A, 7) float32: boxes at the anchor, nearest first: x, y, yaw, length, width, vx, vy
  (velocity 0 where the source has none); `agents_mask` (A,) bool: the real rows (the rest is padding).
- `bev` (L, S, S) uint8: the map layers rasterised around the ego, 1 inside a polygon; row 0 lies
  `bev_range_m` ahead, column 0 `bev_range_m` to the left, cells `bev_resolution_m` wide.
- `index` () int64 and `window_id` str: the position in this dataset and the window (LOG_ID/ANCHOR).

Offsets are in seconds relative to the anchor, in the spirit of LeRobot's `delta_timestamps`:
`delta_s={"clip": [-1.5, -0.5, 0.0], "future_poses": [1.0, 2.0, 3.0]}` picks those frames of each
window. Every offset must fall on a frame (a multiple of 1 / fps, within `tolerance_s`) inside the
window: from -(history - 1) / fps to future / fps. By default the clip and the history poses are the
window's `history` frames and the future poses its `future` frames.

The per-window conditions and targets come from the functions DAWN's training reads its windows
with (`dawn_data.targets.window_targets`, `dawn_data.ego_status`), the boxes and map polygons through
the frame transforms the evaluation scenes use (`dawn_data.anchor_frame`), and the clips through one
pool of open video readers per process (`dawn_data.reader_pool`), opened lazily inside the worker and
never carried through a fork or a pickle. `WindowLoader` is a DataLoader that forks its workers the
same way training does (`fork_safe_iter`, `fork_safe_worker_init`).

This module imports torch; the conversion path (`dawn-data convert`, `dawn_data.dataset`) never does.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import polars as pl
import pyarrow.parquet as pq
import shapely
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset

from dawn_data.anchor_frame import MAP_CLIP_M, MAP_LAYERS, boxes_in_frame, geoms_in_frame
from dawn_data.dataset import Dataset
from dawn_data.ego_status import EGO_STATUS_COLUMNS
from dawn_data.errors import DawnDataError
from dawn_data.reader_pool import ProcessReaders, fork_safe_iter, fork_safe_worker_init
from dawn_data.targets import WindowTargets, poses_in_frame, window_targets
from dawn_data.windows import find_windows, select_split

FIELDS = ("clip", "ego_status", "command", "history_poses", "future_poses", "agents", "bev")
DEFAULT_FIELDS = ("clip", "ego_status", "command", "history_poses", "future_poses", "agents")
OFFSET_FIELDS = ("clip", "history_poses", "future_poses")


class WindowDataset(TorchDataset):
    """Windows of a unified dataset as dicts of tensors (see the module docstring for the fields).

    Args:
        root: the unified dataset folder.
        history, future: frames before and including the anchor, and after it: which window index
            (`windows-h{history}-f{future}-s*`) to read; `stride` picks one (default: the smallest).
        split: "train", "val", "test", or None / "all" for every window.
        fields: which of `FIELDS` to return (default: all but `bev`).
        delta_s: seconds relative to the anchor for `clip`, `history_poses` and `future_poses`.
        ego_features, history_poses: the ego-status vector, as DAWN's `[model.conditioning]`
            (default: `EGO_STATUS_COLUMNS` and no past poses, DAWN's defaults too).
        max_agents: rows of `agents` (the nearest boxes within `agent_radius_m` are kept).
        bev_layers, bev_range_m, bev_resolution_m: the raster: map layers, half-width and cell size.
        windows: windows to serve instead of the index that `history`, `future` and `stride` find
            (at least the columns window_id, log_id, anchor_frame, split), e.g. the windows a latent
            cache holds; each must span `history` + `future` frames of its log. `split` still applies.

    `targets` holds every window's ego status, command and `future` poses as arrays (None when no
    field needs them): what the `ego_status`, `command` and `future_poses` fields index.
    """

    def __init__(
        self,
        root: str | Path,
        history: int = 4,
        future: int = 12,
        stride: int | None = None,
        split: str | None = None,
        fields: Sequence[str] | None = None,
        delta_s: Mapping[str, Sequence[float]] | None = None,
        tolerance_s: float = 1e-3,
        ego_features: Sequence[str] | None = None,
        history_poses: int = 0,
        max_agents: int = 32,
        agent_radius_m: float = 60.0,
        bev_layers: Sequence[str] = MAP_LAYERS,
        bev_range_m: float = 32.0,
        bev_resolution_m: float = 0.5,
        max_open_videos: int = 32,
        windows: pl.DataFrame | None = None,
    ) -> None:
        self.dataset = Dataset(root)
        self.fields = tuple(DEFAULT_FIELDS if fields is None else fields)
        unknown = [f for f in self.fields if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown fields {unknown}; WindowDataset fields are {', '.join(FIELDS)}")
        self.history, self.future = history, future
        if windows is None:
            windows, self.stride = find_windows(self.dataset, history, future, stride)
        else:
            self._check_windows(windows)
            self.stride = stride
        self.windows = select_split(windows, split)
        self.fps = self.dataset.fps
        self.offsets = self._frame_offsets(delta_s or {}, tolerance_s)
        self.offsets_s = {k: [o / self.fps for o in v] for k, v in self.offsets.items()}
        self.ego_features = list(EGO_STATUS_COLUMNS if ego_features is None else ego_features)
        self.history_poses = history_poses
        self.max_agents, self.agent_radius_m = max_agents, agent_radius_m
        self.bev_layers, self.bev_range_m, self.bev_resolution_m = (
            tuple(bev_layers),
            bev_range_m,
            bev_resolution_m,
        )
        self.bev_size = int(round(2 * bev_range_m / bev_resolution_m))

        self.window_ids = self.windows["window_id"].to_list()
        self.log_ids = self.windows["log_id"].to_list()
        self.anchors = self.windows["anchor_frame"].to_numpy().astype(np.int64)
        self.targets: WindowTargets | None = None
        self._future_columns = np.asarray(self.offsets["future_poses"]) - 1
        self._poses: np.ndarray | None = None  # the logs' frames, read only for the fields that need them
        if any(f in self.fields for f in ("ego_status", "command", "future_poses")):
            self.targets = window_targets(
                self.dataset, self.windows, self.ego_features, future, history_poses
            )
        if any(f in self.fields for f in ("history_poses", "agents", "bev")):
            self._read_frames()
        cameras = dict(zip(self.dataset.logs["log_id"].to_list(), self.dataset.logs["camera"].to_list()))
        self._videos = {log: self.dataset.video_path(log, cameras[log]) for log in set(self.log_ids)}
        self._readers = ProcessReaders(max_open_videos)  # one pool per process, opened where it reads
        self._maps: dict[str, dict[str, list]] = {}

    def _check_windows(self, windows: pl.DataFrame) -> None:
        """Given windows need a window id, log, anchor frame and split, and must lie inside their logs
        (`first_frame` and `last_frame`, where given, must be the anchor's history and future)."""
        missing = sorted({"window_id", "log_id", "anchor_frame", "split"} - set(windows.columns))
        if missing:
            raise DawnDataError(self.dataset.root, f"the windows given lack the column(s) {missing}")
        logs = self.dataset.logs
        num_frames = dict(zip(logs["log_id"].to_list(), logs["num_frames"].to_list()))
        anchor = windows["anchor_frame"].to_numpy().astype(np.int64)
        first, last = anchor - self.history + 1, anchor + self.future
        frames = np.array([num_frames.get(log, 0) for log in windows["log_id"].to_list()], dtype=np.int64)
        bad = (first < 0) | (last >= frames)
        for column, want in (("first_frame", first), ("last_frame", last)):
            if column in windows.columns:
                bad |= windows[column].to_numpy().astype(np.int64) != want
        if bad.any():
            raise DawnDataError(
                self.dataset.root,
                f"window {windows['window_id'][int(np.flatnonzero(bad)[0])]} does not span "
                f"{self.history} history and {self.future} future frames of its log",
            )

    def _frame_offsets(
        self, delta_s: Mapping[str, Sequence[float]], tolerance_s: float
    ) -> dict[str, list[int]]:
        unknown = sorted(set(delta_s) - set(OFFSET_FIELDS))
        if unknown:
            raise ValueError(f"delta_s has keys {unknown}; offsets apply to {', '.join(OFFSET_FIELDS)}")
        past = list(range(-(self.history - 1), 1))
        offsets = {"clip": past, "history_poses": past, "future_poses": list(range(1, self.future + 1))}
        for key, seconds in delta_s.items():
            frames = []
            for t in seconds:
                k = int(round(float(t) * self.fps))
                if abs(float(t) - k / self.fps) > tolerance_s:
                    raise ValueError(f"delta_s[{key!r}]: {t} s is not on a frame at {self.fps:g} Hz")
                if not -(self.history - 1) <= k <= self.future:
                    raise ValueError(
                        f"delta_s[{key!r}]: {t} s is outside the window "
                        f"({-(self.history - 1) / self.fps:g} s to {self.future / self.fps:g} s)"
                    )
                frames.append(k)
            if not frames:
                raise ValueError(f"delta_s[{key!r}] is empty")
            offsets[key] = frames
        return offsets

    def _read_frames(self) -> None:
        """The windows' logs' poses (NumPy) and boxes (Arrow, decoded per item), indexed by log row."""
        columns = ["log_id", "frame_index", "ego_x", "ego_y", "ego_yaw"]
        if "agents" in self.fields:
            columns.append("agents")
        logs = sorted(set(self.log_ids))
        frames = (
            self.dataset.scan_frames()
            .filter(pl.col("log_id").is_in(logs))
            .select(columns)
            .collect()
            .sort("log_id", "frame_index")
        )
        log_col = frames["log_id"].to_numpy()
        starts = np.flatnonzero(np.r_[True, log_col[1:] != log_col[:-1]])
        self._log_start = dict(zip(log_col[starts].tolist(), starts.tolist()))
        self._poses = frames.select("ego_x", "ego_y", "ego_yaw").to_numpy().astype(np.float64)
        self._agents = frames["agents"].to_arrow() if "agents" in self.fields else None

    def __len__(self) -> int:
        return len(self.anchors)

    @property
    def ego_status_dim(self) -> int:
        """Length of the `ego_status` vector: the features, then 3 values per past pose."""
        return len(self.ego_features) + 3 * self.history_poses

    def _poses_at(self, row: int, offsets: list[int]) -> np.ndarray:
        anchor = self._poses[row]
        at = self._poses[row + np.asarray(offsets)]
        return poses_in_frame(at[:, 0], at[:, 1], at[:, 2], *anchor).astype(np.float32)

    def _agents_at(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        ox, oy, oyaw = self._poses[row]
        _, _, boxes = boxes_in_frame(self._agents[row].as_py(), ox, oy, oyaw, self.agent_radius_m)
        boxes = boxes[np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")][: self.max_agents]
        out = np.zeros((self.max_agents, boxes.shape[1]), np.float32)
        out[: len(boxes)] = np.nan_to_num(boxes)
        mask = np.zeros(self.max_agents, bool)
        mask[: len(boxes)] = True
        return out, mask

    def _map(self, log_id: str) -> dict[str, list]:
        """One log's map polygons by layer (the last log's stay cached). Read with pyarrow, not polars:
        polars' thread pool deadlocks in a process forked from one that has used it."""
        if log_id not in self._maps:
            path = self.dataset.map_path(log_id)
            by_layer: dict[str, list] = {layer: [] for layer in self.bev_layers}
            if path.exists():
                table = pq.read_table(path, columns=["layer", "geometry"], use_threads=False)
                geoms = shapely.from_wkb(table.column("geometry").to_pylist())
                for layer, geom in zip(table.column("layer").to_pylist(), geoms):
                    if layer in by_layer:
                        by_layer[layer].append(geom)
            self._maps = {log_id: by_layer}
        return self._maps[log_id]

    def _bev(self, log_id: str, row: int) -> np.ndarray:
        ox, oy, oyaw = self._poses[row]
        size, res, r = self.bev_size, self.bev_resolution_m, self.bev_range_m
        out = np.zeros((len(self.bev_layers), size, size), np.uint8)
        for li, layer in enumerate(self.bev_layers):
            for geom in geoms_in_frame(self._map(log_id)[layer], ox, oy, oyaw, min(MAP_CLIP_M, 2 * r)):
                for poly in getattr(geom, "geoms", [geom]):
                    rings = [np.asarray(poly.exterior.coords)] + [
                        np.asarray(h.coords) for h in poly.interiors
                    ]
                    # cell (i, j) covers x in r - (i + 1) res .. r - i res, y in r - (j + 1) res .. r - j res
                    pixels = [np.stack([(r - p[:, 1]) / res, (r - p[:, 0]) / res], axis=1) for p in rings]
                    shift = 4  # sub-pixel vertices: cv2 takes fixed-point coordinates
                    pts = [np.round((p - 0.5) * (1 << shift)).astype(np.int32) for p in pixels]
                    cv2.fillPoly(out[li], pts[:1], 1, lineType=cv2.LINE_8, shift=shift)
                    if len(pts) > 1:
                        cv2.fillPoly(out[li], pts[1:], 0, lineType=cv2.LINE_8, shift=shift)
        return out

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        log_id, anchor = self.log_ids[i], int(self.anchors[i])
        row = self._log_start[log_id] + anchor if self._poses is not None else -1
        item: dict[str, Any] = {"index": torch.tensor(i), "window_id": self.window_ids[i]}
        if "clip" in self.fields:
            frames = [anchor + k for k in self.offsets["clip"]]
            item["clip"] = torch.from_numpy(self._readers.read(self._videos[log_id], frames))
        if "ego_status" in self.fields:
            item["ego_status"] = torch.from_numpy(self.targets.ego_status[i])
        if "command" in self.fields:
            item["command"] = torch.tensor(int(self.targets.command[i]))
        if "history_poses" in self.fields:
            item["history_poses"] = torch.from_numpy(self._poses_at(row, self.offsets["history_poses"]))
        if "future_poses" in self.fields:  # targets.trajectory[:, k - 1] is the pose k frames ahead
            item["future_poses"] = torch.from_numpy(self.targets.trajectory[i, self._future_columns])
        if "agents" in self.fields:
            boxes, mask = self._agents_at(row)
            item["agents"], item["agents_mask"] = torch.from_numpy(boxes), torch.from_numpy(mask)
        if "bev" in self.fields:
            item["bev"] = torch.from_numpy(self._bev(log_id, row))
        return item


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Items -> a batch: tensors stacked on a new first axis, strings (window ids) as a list."""
    batch: dict[str, Any] = {}
    for key in items[0]:
        values = [item[key] for item in items]
        batch[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else values
    return batch


class _Iterated:
    """What `fork_safe_iter` needs of a loader, without recursing into `WindowLoader.__iter__`."""

    def __init__(self, loader: DataLoader) -> None:
        self.loader, self.num_workers = loader, loader.num_workers

    def __iter__(self):
        return DataLoader.__iter__(self.loader)


class _WorkerInit:
    """`fork_safe_worker_init`, then the caller's own `worker_init_fn` (picklable, for spawn too)."""

    def __init__(self, then: Callable[[int], None] | None) -> None:
        self.then = then

    def __call__(self, worker_id: int) -> None:
        fork_safe_worker_init(worker_id)
        if self.then is not None:
            self.then(worker_id)


class WindowLoader(DataLoader):
    """A DataLoader over a `WindowDataset` (or a dataset built on one) with `collate`, whose worker
    processes fork safely: the parent collects and freezes its garbage while they fork, and each worker
    drops the video scaler it inherited (`dawn_data.reader_pool`). Takes every DataLoader argument;
    DAWN's training loop loads its batches with it."""

    def __init__(self, dataset: TorchDataset, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("collate_fn", collate)
        kwargs["worker_init_fn"] = _WorkerInit(kwargs.get("worker_init_fn"))
        super().__init__(dataset, *args, **kwargs)

    def __iter__(self):
        return fork_safe_iter(_Iterated(self))
