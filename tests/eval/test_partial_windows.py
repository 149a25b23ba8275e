"""The windows the nuScenes protocol adds where a log ends early: which anchors, and their last frame."""

from __future__ import annotations

from types import SimpleNamespace

import polars as pl

from dawn_data.schema import arrow_schema
from dawn_data.windows import windows_for_log
from dawn_model.evaluate import partial_future_windows

HISTORY, FUTURE, STRIDE = 4, 12, 2


def fake_dataset(logs: dict[str, list[int]]) -> SimpleNamespace:
    """Frames (log_id, frame_index, timestamp_us) at 2 Hz with the given timestamps (in half seconds)."""
    frames = pl.DataFrame(
        {
            "log_id": [log for log, ticks in logs.items() for _ in ticks],
            "frame_index": [k for ticks in logs.values() for k in range(len(ticks))],
            "timestamp_us": [t * 500_000 for ticks in logs.values() for t in ticks],
        }
    )
    return SimpleNamespace(
        fps=2.0,
        scan_frames=frames.lazy,
        logs=pl.DataFrame({"log_id": list(logs), "split": ["val"] * len(logs)}),
    )


def index_of(ds: SimpleNamespace) -> pl.DataFrame:
    """The window index the dataset would have (dawn_data.windows.build_index's rows)."""
    rows = {k: [] for k in ("window_id", "log_id", "anchor_frame", "first_frame", "last_frame", "split")}
    for (log,), part in ds.scan_frames().collect().group_by("log_id", maintain_order=True):
        for a in windows_for_log(part["timestamp_us"].to_numpy(), 2.0, HISTORY, FUTURE, STRIDE):
            for k, v in zip(rows, (f"{log}/{a:05d}", log, a, a - HISTORY + 1, a + FUTURE, "val")):
                rows[k].append(v)
    return pl.DataFrame(rows, schema=pl.from_arrow(arrow_schema("windows").empty_table()).schema)


def test_partial_windows_end_with_the_log_or_at_a_gap():
    # log a: 30 consecutive frames; log b: frames 0-19, a 3 s gap, frames 20-29
    ds = fake_dataset({"a": list(range(30)), "b": list(range(20)) + list(range(26, 36))})
    index = index_of(ds)
    extra = partial_future_windows(ds, index, HISTORY, FUTURE, STRIDE)
    assert extra.schema == index.schema
    a = extra.filter(pl.col("log_id") == "a")
    # full windows: anchors 3, 5, .., 17 (17 + 12 = 29); then 19 .. 29 on the stride grid, cut at frame 29
    assert index.filter(pl.col("log_id") == "a")["anchor_frame"].to_list() == list(range(3, 18, 2))
    assert a["anchor_frame"].to_list() == list(range(19, 30, 2))
    assert set(a["last_frame"].to_list()) == {29}
    assert a["window_id"].to_list()[0] == "a/00019" and a["first_frame"].to_list()[0] == 16
    b = extra.filter(pl.col("log_id") == "b")
    # full windows before the gap: anchors 3, 5, 7 (7 + 12 = 19, the run's last frame); the rest of the
    # run is cut at 19; after the gap, 23 is the first anchor with its 4 history frames in one run
    assert index.filter(pl.col("log_id") == "b")["anchor_frame"].to_list() == [3, 5, 7]
    assert b["anchor_frame"].to_list() == [9, 11, 13, 15, 17, 19, 23, 25, 27, 29]
    assert b["last_frame"].to_list() == [19] * 6 + [29] * 4
    assert not set(zip(index["log_id"], index["anchor_frame"])) & set(
        zip(extra["log_id"], extra["anchor_frame"])
    )
