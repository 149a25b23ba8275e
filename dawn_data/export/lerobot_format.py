"""Facts of the LeRobot dataset v3.0 on-disk format that the exporter writes.

Layout (every path relative to the dataset root):

    meta/info.json                               codebase_version "v3.0", fps (an integer), features,
                                                 totals, chunk/file size limits, path templates, splits
    meta/stats.json                              per feature: min, max, mean, std, count, q01 ... q99
    meta/tasks.parquet                           task_index, task (the pandas index column)
    meta/episodes/chunk-CCC/file-FFF.parquet     one row per episode: length, tasks, where its rows
                                                 and video segments are, and its own stats/* columns
    data/chunk-CCC/file-FFF.parquet              one row per frame, whole episodes per file
    videos/KEY/chunk-CCC/file-FFF.mp4            whole episodes per file, back to back; episode e of a
                                                 file plays from videos/KEY/from_timestamp to
                                                 videos/KEY/to_timestamp

A file index runs up to `chunks_size - 1`, then the chunk index moves on. A reader finds frame k of
episode e in its video at `from_timestamp + timestamp`, with `timestamp = k / fps` (float32), within
a tolerance of 1e-4 s, so segment boundaries are counted in whole frames, never summed durations.
"""

from __future__ import annotations

import json
from typing import Any

import pyarrow as pa

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_NAMES = ("min", "max", "mean", "std", "count") + tuple(f"q{int(q * 100):02d}" for q in QUANTILES)

# Columns LeRobot adds to every dataset; their dtypes are part of the format.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

_ARROW = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}


def chunk_file(position: int, chunks_size: int) -> tuple[int, int]:
    """(chunk_index, file_index) of the position-th file of a sequence."""
    return position // chunks_size, position % chunks_size


def arrow_type(feature: dict[str, Any]) -> pa.DataType:
    """The Parquet column type of a non-video feature, as Hugging Face `datasets` stores it:
    shape (1,) is a scalar, shape (n,) a fixed-size list of n."""
    base = _ARROW[feature["dtype"]]
    shape = list(feature["shape"])
    if shape == [1]:
        return base
    if len(shape) == 1:
        return pa.list_(base, shape[0])
    raise ValueError(f"features of shape {shape} are not written by this exporter")


def hf_feature(feature: dict[str, Any]) -> dict[str, Any]:
    """The feature as `datasets` serialises it in a Parquet file's "huggingface" metadata."""
    value = {"dtype": feature["dtype"], "_type": "Value"}
    if list(feature["shape"]) == [1]:
        return value
    return {"feature": value, "length": int(feature["shape"][0]), "_type": "List"}


def data_schema(features: dict[str, dict[str, Any]]) -> pa.Schema:
    """Schema of data/*.parquet: every non-video feature, in feature order, with the metadata that
    lets `datasets` read fixed-size lists back as such."""
    columns = {k: f for k, f in features.items() if f["dtype"] != "video"}
    meta = {"info": {"features": {k: hf_feature(f) for k, f in columns.items()}}}
    return pa.schema(
        [pa.field(k, arrow_type(f)) for k, f in columns.items()],
        metadata={"huggingface": json.dumps(meta)},
    )


def tasks_schema() -> pa.Schema:
    """meta/tasks.parquet as pandas writes a frame indexed by task: LeRobot reads it with
    `pd.read_parquet` and looks tasks up by that index."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return pa.schema(
        [pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
