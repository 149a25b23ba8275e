"""Reading a unified dataset: metadata first, lazy columnar frames, videos by frame index."""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from dawn_data.errors import DawnDataError
from dawn_data.video import VideoReader


def windows_filename(history: int, future: int, stride: int) -> str:
    return f"windows-h{history}-f{future}-s{stride}.parquet"


class Dataset:
    """A unified dataset on disk (docs/architecture.md, "The unified dataset").

    >>> ds = Dataset("data/synth")
    >>> ds.frames(log_id=ds.log_ids[0], columns=["frame_index", "ego_x"])
    >>> ds.read_video(ds.log_ids[0], [0, 5, 9])   # (3, H, W, 3) uint8
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise DawnDataError(info_path, "not a unified dataset (meta/info.json is missing)")
        try:
            self.info: dict[str, Any] = json.loads(info_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise DawnDataError(info_path, f"invalid JSON: {e}") from e

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of every video frame."""
        return int(self.info["image_width"]), int(self.info["image_height"])

    @property
    def frames_files(self) -> list[Path]:
        return [self.root / f for f in self.info["frames_files"]]

    @cached_property
    def logs(self) -> pl.DataFrame:
        return pl.read_parquet(self.root / "meta" / "logs.parquet")

    @property
    def log_ids(self) -> list[str]:
        return self.logs["log_id"].to_list()

    def log(self, log_id: str) -> dict[str, Any]:
        rows = self.logs.filter(pl.col("log_id") == log_id)
        if rows.height != 1:
            raise KeyError(f"unknown log {log_id!r}")
        return rows.row(0, named=True)

    def scan_frames(self) -> pl.LazyFrame:
        """All frames as a lazy polars query (nothing is read until collected)."""
        return pl.scan_parquet([str(p) for p in self.frames_files])

    def frames(self, log_id: str | None = None, columns: list[str] | None = None) -> pl.DataFrame:
        q = self.scan_frames()
        if log_id is not None:
            q = q.filter(pl.col("log_id") == log_id)
        if columns is not None:
            q = q.select(columns)
        return q.collect()

    def video_path(self, log_id: str, camera: str | None = None) -> Path:
        camera = camera or self.log(log_id)["camera"]
        return self.root / "videos" / camera / f"{log_id}.mp4"

    def read_video(self, log_id: str, indices: list[int], camera: str | None = None) -> np.ndarray:
        """Frames `indices` of a log's video -> (N, H, W, 3) uint8 RGB."""
        with VideoReader(self.video_path(log_id, camera)) as reader:
            return reader.read(indices)

    def map_path(self, log_id: str) -> Path:
        return self.root / "maps" / f"{log_id}.parquet"

    def map_polygons(self, log_id: str, layer: str = "drivable_area") -> list:
        """Shapely geometries of one map layer of a log (empty when the log has no map)."""
        import shapely

        path = self.map_path(log_id)
        if not path.exists():
            return []
        table = pl.read_parquet(path).filter(pl.col("layer") == layer)
        return list(shapely.from_wkb(table["geometry"].to_list()))

    def windows(self, history: int = 4, future: int = 12, stride: int = 1) -> pl.DataFrame:
        path = self.root / "index" / windows_filename(history, future, stride)
        if not path.exists():
            raise DawnDataError(path, "window index not built; run `dawn-data index` first")
        return pl.read_parquet(path)

    def camera(self, log_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3), sensor2ego (4, 4)) of a log's camera at the dataset image size."""
        row = self.log(log_id)
        return (
            np.array(row["camera_intrinsics"], dtype=np.float64).reshape(3, 3),
            np.array(row["camera_sensor2ego"], dtype=np.float64).reshape(4, 4),
        )
