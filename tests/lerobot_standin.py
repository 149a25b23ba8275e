"""A stand-in for LeRobot's `LeRobotDataset` (lerobot 0.7.1, dataset format v3.0) for the tests.

`lerobot` cannot be installed beside this toolkit (it needs Python >= 3.12, numpy >= 2 and its own
torch), so the tests read exports the way LeRobot does, rule by rule; `scripts/check_lerobot.sh` runs
the real thing. What LeRobot does, and this reader repeats:

- meta/info.json: `codebase_version` "v3.0" (same major version), a positive integer `fps`, the five
  default features with their dtypes; `data_path` / `video_path` templates formatted with
  `chunk_index`, `file_index` (and `video_key`).
- meta/tasks.parquet is read with pandas and indexed by its `task` column (the pandas metadata says
  so); an item's task is the index label of row `task_index`.
- meta/episodes/*/*.parquet and data/*/*.parquet are concatenated in sorted path order.
- Data columns are typed by the features: shape (1,) is a scalar, (n,) a list of length n; an item's
  floats become float32 and its integers int64 (what `torch.tensor` makes of Python numbers).
- A video frame is looked up at `from_timestamp + timestamp` of the row's episode: seek to the
  keyframe before it, decode until a frame at or past it, take the closest, and fail if it is more
  than `tolerance_s` (1e-4 s by default) away. Frames come back channel-first, float32 in [0, 1].
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

DEFAULT_FEATURE_DTYPES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
_ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int8": pa.int8(), "int64": pa.int64()}


class FormatError(AssertionError):
    """The folder breaks a rule LeRobot relies on."""


def _concat(paths: list[Path], what: str) -> pa.Table:
    if not paths:
        raise FormatError(f"no {what} Parquet files")
    return pa.concat_tables([pq.read_table(p) for p in paths])


class StandInLeRobotDataset:
    def __init__(self, root: str | Path, tolerance_s: float = 1e-4) -> None:
        self.root = Path(root)
        self.tolerance_s = tolerance_s
        self.info = json.loads((self.root / "meta" / "info.json").read_text(encoding="utf-8"))
        if not self.info["codebase_version"].startswith("v3."):
            raise FormatError(f"codebase_version {self.info['codebase_version']}")
        if not isinstance(self.info["fps"], int) or self.info["fps"] <= 0:
            raise FormatError(f"fps must be a positive integer, got {self.info['fps']!r}")
        self.fps = self.info["fps"]
        self.features = self.info["features"]
        for key, dtype in DEFAULT_FEATURE_DTYPES.items():
            if self.features[key]["dtype"] != dtype or list(self.features[key]["shape"]) != [1]:
                raise FormatError(f"default feature {key}: {self.features[key]}")
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.tasks = self._load_tasks()
        self.episodes = _concat(sorted((self.root / "meta" / "episodes").glob("*/*.parquet")), "episode")
        self.episodes = self.episodes.to_pylist()
        self.data = _concat(sorted((self.root / "data").glob("*/*.parquet")), "data")
        self._check_data_schema()

    def _load_tasks(self) -> list[str]:
        table = pq.read_table(self.root / "meta" / "tasks.parquet")
        pandas_meta = json.loads(table.schema.metadata[b"pandas"])
        if pandas_meta["index_columns"] != ["task"]:
            raise FormatError(f"tasks.parquet is indexed by {pandas_meta['index_columns']}, not task")
        order = np.argsort(table.column("task_index").to_numpy())
        tasks = [table.column("task").to_pylist()[i] for i in order]
        if sorted(table.column("task_index").to_pylist()) != list(range(len(tasks))):
            raise FormatError("task_index is not 0..N-1")
        return tasks

    def _check_data_schema(self) -> None:
        expected = {}
        for key, f in self.features.items():
            if f["dtype"] == "video":
                continue
            base = _ARROW[f["dtype"]]
            expected[key] = base if list(f["shape"]) == [1] else pa.list_(base, f["shape"][0])
        actual = {name: self.data.schema.field(name).type for name in self.data.column_names}
        if actual != expected:
            raise FormatError(f"data columns {actual} do not match the features {expected}")

    def __len__(self) -> int:
        return self.info["total_frames"]

    @property
    def num_episodes(self) -> int:
        return self.info["total_episodes"]

    def video_path(self, episode: dict, key: str) -> Path:
        return self.root / self.info["video_path"].format(
            video_key=key,
            chunk_index=episode[f"videos/{key}/chunk_index"],
            file_index=episode[f"videos/{key}/file_index"],
        )

    def decode(self, path: Path, timestamps: list[float]) -> np.ndarray:
        """Frames nearest to `timestamps` (s) -> (N, 3, H, W) float32 in [0, 1]."""
        first, last = min(timestamps), max(timestamps)
        frames, times = [], []
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            container.seek(round(first / stream.time_base) - 1, backward=True, any_frame=False, stream=stream)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                frames.append(frame.to_ndarray(format="rgb24").transpose(2, 0, 1))
                times.append(t)
                if t >= last:
                    break
        dist = np.abs(np.asarray(timestamps, np.float64)[:, None] - np.asarray(times)[None, :])
        nearest = dist.argmin(axis=1)
        if not (dist.min(axis=1) <= self.tolerance_s).all():
            raise FormatError(f"{path}: no frame within {self.tolerance_s} s of {timestamps} (have {times})")
        return np.stack([frames[i] for i in nearest]).astype(np.float32) / 255.0

    def __getitem__(self, idx: int) -> dict:
        row = self.data.slice(idx, 1).to_pylist()[0]
        item = {}
        for key, value in row.items():
            arr = np.asarray(value)
            item[key] = arr.astype(np.float32 if arr.dtype.kind == "f" else np.int64)
        episode = self.episodes[int(row["episode_index"])]
        for key in self.video_keys:
            ts = episode[f"videos/{key}/from_timestamp"] + float(np.float32(row["timestamp"]))
            item[key] = self.decode(self.video_path(episode, key), [ts])[0]
        item["task"] = self.tasks[int(row["task_index"])]
        return item
