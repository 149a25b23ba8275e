"""The converter core, index and validation on an in-memory source (no corpus format involved)."""

import json

import numpy as np
import polars as pl
import pytest

from dawn_data.convert import ConvertOptions, convert, parse_shard, select_shard
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.image import resize_cover
from dawn_data.resample import resample_indices
from dawn_data.validate import validate
from dawn_data.windows import build_index, windows_for_log
from dawn_data.writer import staging_dir
from tests.fixtures.pattern_source import PatternSource, pattern_image


def _convert(src, out, **kw):
    opts = ConvertOptions(width=256, height=128, **kw.pop("opts", {}))
    return convert("pattern", src, out, options=opts, **kw)


def test_convert_resamples_writes_layout_and_validates(pattern_source, tmp_path):
    out = tmp_path / "ds"
    summary = _convert(pattern_source, out)
    # 10 Hz -> 2 Hz: every 5th frame, plus the last frame when it is within 0.1 s of the next
    # slot (log-a ends at 5.9 s, log-b at 4.4 s); the empty log is skipped with its reason.
    assert summary.logs == 3 and summary.frames == 13 + 10 + 2
    assert summary.skipped == {"log-empty": "log has no frames"}
    assert not staging_dir(out).exists()
    ds = Dataset(out)
    assert ds.log_ids == ["log-a", "log-b", "log-short"]
    assert ds.info["num_frames"] == 25 and ds.info["fps"] == 2.0 and ds.image_size == (256, 128)
    frames = ds.frames(log_id="log-a").sort("frame_index")
    assert frames["frame_index"].to_list() == list(range(13))
    # frame k of the dataset is source frame 5k (the last one: 59): x = 100 + 5 m/s * t
    source = [5 * k for k in range(12)] + [59]
    np.testing.assert_allclose(frames["ego_x"].to_numpy(), 100 + 0.5 * np.array(source), atol=1e-9)
    assert frames["source_token"].to_list() == [f"log-a-{k}" for k in source]
    agents = frames["agents"][3].to_list()
    assert agents[0]["track_id"] == "t1" and agents[0]["x"] == pytest.approx(127.5)
    # the video holds the same frames, resized (320x180 -> cover 256x128 means scale 0.8, crop 8 rows)
    video = ds.read_video("log-a", [0, 7, 11])
    assert video.shape == (3, 128, 256, 3)
    for got, k in zip(video, [0, 35, 55]):
        expect = resize_cover(pattern_image(k), 256, 128)
        assert np.abs(got.astype(int) - expect).mean() < 4
        assert np.abs(got.astype(int) - resize_cover(pattern_image(k + 5), 256, 128)).mean() > 20
    K, _ = ds.camera("log-a")
    np.testing.assert_allclose(K[0, 0], 160 * 0.8)
    np.testing.assert_allclose(K[1, 2], (89.5 + 0.5) * 0.8 - 0.5 - 8)
    assert validate(out) == []


def test_index_windows_never_cross_logs_and_short_logs_have_none(pattern_source, tmp_path):
    out = tmp_path / "ds"
    _convert(pattern_source, out)
    ds = Dataset(out)
    path = build_index(ds, history=4, future=5, stride=2)
    assert path.name == "windows-h4-f5-s2.parquet"
    w = ds.windows(4, 5, 2)
    assert set(w["log_id"]) == {"log-a", "log-b"}  # log-short has 2 frames < 9
    a = w.filter(pl.col("log_id") == "log-a")
    assert a["anchor_frame"].to_list() == [3, 5, 7]  # anchors 3..7 (13 frames, 5 future), stride 2
    assert w.filter(pl.col("log_id") == "log-b")["anchor_frame"].to_list() == [3]  # 10 frames, stride 2
    assert (w["last_frame"] <= w["log_id"].replace_strict({"log-a": 12, "log-b": 9})).all()
    assert w.filter(pl.col("log_id") == "log-b")["split"].unique().to_list() == ["val"]
    assert validate(out) == []


def test_windows_skip_time_gaps():
    t = (np.r_[np.arange(8), np.arange(10, 20)] * 500_000).astype(np.int64)
    anchors = windows_for_log(t, 2.0, history=2, future=2, stride=1)
    # run 1 = frames 0..7, run 2 = frames 8..17: no window may contain both frame 7 and frame 8
    assert all(not (a - 1 <= 7 < a + 2 and a - 1 <= 8 <= a + 2) for a in anchors)
    assert anchors == [1, 2, 3, 4, 5] + [9, 10, 11, 12, 13, 14, 15]


def test_resample_reports_gaps_never_duplicates():
    t = np.array([0, 100, 200, 300, 400, 1500, 1600, 2000], dtype=np.int64) * 1000  # 10 Hz with a 1.1 s hole
    r = resample_indices(t, fps=2.0)
    assert r.indices == sorted(set(r.indices))
    # slots 0, 0.5 (0.4 is within 0.1 s), 0.95 (nothing near: a gap), 1.45 -> 1.5, 1.975 -> 2.0
    assert t[r.indices].tolist() == [0, 400_000, 1_500_000, 2_000_000]
    assert r.gaps == [0.95]


def test_resample_keeps_the_target_rate_from_sources_it_does_not_divide():
    for hz in (5.0, 12.0, 20.0, 2.0):
        t = (np.arange(int(60 * hz)) * 1e6 / hz).astype(np.int64)
        r = resample_indices(t, fps=2.0)
        assert r.gaps == [], hz
        picked = t[r.indices] / 1e6
        # 60 s at 2 Hz, plus the 60.0 s slot when the last frame is within 0.1 s of it
        assert len(picked) == (121 if 60 - (len(t) - 1) / hz <= 0.1 else 120), hz
        # every kept frame within the tolerance (0.1 s) of its slot on the 2 Hz grid
        assert np.abs(picked - 0.5 * np.arange(len(picked))).max() <= 0.1 + 1e-9, hz


def test_resample_follows_a_drifting_clock():
    rng = np.random.default_rng(0)
    steps = 0.5 * 1.01 + rng.uniform(-0.02, 0.02, 80)  # a 2 Hz source running 1 % slow, with jitter
    t = (np.r_[0, np.cumsum(steps)] * 1e6).astype(np.int64)
    r = resample_indices(t, fps=2.0)
    assert r.indices == list(range(len(t))) and r.gaps == []


def test_validate_names_every_problem(pattern_source, tmp_path):
    out = tmp_path / "ds"
    _convert(pattern_source, out)
    build_index(Dataset(out), 4, 6, 1)
    (out / "videos" / "CAM_FRONT" / "log-b.mp4").unlink()
    info = json.loads((out / "meta" / "info.json").read_text())
    info["num_frames"] = 999
    (out / "meta" / "info.json").write_text(json.dumps(info))
    import pyarrow.parquet as pq

    idx = out / "index" / "windows-h4-f6-s1.parquet"
    pq.write_table(pq.read_table(idx).slice(1), idx)
    problems = validate(out)
    text = "\n".join(problems)
    assert "log-b.mp4: missing" in text
    assert "num_frames 999" in text
    assert "windows-h4-f6-s1.parquet: 0 windows that should not exist, 1 missing" in text
    assert len(problems) == 3


def test_failed_conversion_leaves_nothing(pattern_source, tmp_path, monkeypatch):
    def broken(self, log):
        if log == "log-b":
            raise DawnDataError(self.root / log / "0003.jpg", "corrupt JPEG")
        return original(self, log)

    original = PatternSource.read_log
    monkeypatch.setattr(PatternSource, "read_log", broken)
    out = tmp_path / "ds"
    with pytest.raises(DawnDataError, match="0003.jpg: corrupt JPEG"):
        _convert(pattern_source, out)
    assert not out.exists() and not staging_dir(out).exists()


@pytest.mark.parametrize("broken", ["log-a", "log-short"])
def test_a_failure_in_a_worker_or_in_the_converting_process_leaves_nothing(pattern_source, tmp_path, broken):
    # With 3 workers and 4 logs, log-a goes to a pool worker and log-short, the last, is converted
    # by the converting process itself.
    out = tmp_path / "ds"
    with pytest.raises(DawnDataError, match="0003.jpg: corrupt JPEG"):
        _convert(pattern_source, out, workers=3, opts={"source_options": {"broken": broken}})
    assert not out.exists() and not staging_dir(out).exists()


@pytest.mark.parametrize("workers", [2, 3])
def test_parallel_equals_serial(pattern_source, tmp_path, workers):
    a, b = tmp_path / "a", tmp_path / "b"
    _convert(pattern_source, a)
    _convert(pattern_source, b, workers=workers)
    for rel in ["data/frames-00000.parquet", "meta/logs.parquet", "videos/CAM_FRONT/log-a.mp4"]:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_shards_partition_logs():
    logs = [f"l{i}" for i in range(7)]
    parts = [select_shard(logs, parse_shard(f"{i}/3")) for i in range(3)]
    assert sorted(sum(parts, [])) == logs and all(parts)
    with pytest.raises(ValueError):
        parse_shard("3/3")


def test_merged_shards_equal_unsharded_run(pattern_source, tmp_path):
    from dawn_data.merge import merge

    full = tmp_path / "full"
    _convert(pattern_source, full)
    shards = []
    for i in range(3):
        shards.append(tmp_path / f"shard{i}")
        _convert(pattern_source, shards[-1], shard=(i, 3))
    assert Dataset(shards[0]).info["shard"] == "0/3"
    merged = merge(list(reversed(shards)), tmp_path / "merged")
    for rel in ["data/frames-00000.parquet", "meta/logs.parquet", "videos/CAM_FRONT/log-b.mp4"]:
        assert (full / rel).read_bytes() == (merged / rel).read_bytes(), rel
    a = json.loads((full / "meta" / "info.json").read_text())
    b = json.loads((merged / "meta" / "info.json").read_text())
    a.pop("created_utc"), b.pop("created_utc")
    assert a == b
    assert validate(merged) == []
    with pytest.raises(DawnDataError, match="needs 0..2"):
        merge(shards[:2], tmp_path / "incomplete")
    assert not (tmp_path / "incomplete").exists()


def test_interrupted_run_resumes_to_identical_bytes(pattern_source, tmp_path, monkeypatch):
    full = tmp_path / "full"
    _convert(pattern_source, full)

    original = PatternSource.read_log

    def dies_on_b(self, log):
        if log == "log-b":
            raise KeyboardInterrupt
        return original(self, log)

    out = tmp_path / "ds"
    monkeypatch.setattr(PatternSource, "read_log", dies_on_b)
    with pytest.raises(KeyboardInterrupt):
        _convert(pattern_source, out, resume=True)
    assert not out.exists() and (staging_dir(out) / "parts" / "log-a.done").exists()
    calls = []

    def counting(self, log):
        calls.append(log)
        return original(self, log)

    monkeypatch.setattr(PatternSource, "read_log", counting)
    summary = _convert(pattern_source, out, resume=True)
    assert summary.resumed == 1 and "log-a" not in calls
    for rel in ["data/frames-00000.parquet", "meta/logs.parquet", "videos/CAM_FRONT/log-a.mp4"]:
        assert (full / rel).read_bytes() == (out / rel).read_bytes(), rel
