"""Feature statistics in LeRobot's layout: min, max, mean, std, count and the q01 ... q99 quantiles.

Numeric features: per dimension over the frames, ignoring NaN (a value the source lacks stays NaN
in the data; it does not enter the statistics; a dimension with no value at all keeps NaN).
Dataset statistics of numeric features are computed over all frames at once, so they are exact.
Videos: per colour channel over a sample of frames scaled to [0, 1], kept as (3, 1, 1); the dataset
figures combine episodes weighted by their frame counts (exact for min, max, mean and std; the
quantiles are the envelope LeRobot also uses: lowest lower and highest upper quantile).
"""

from __future__ import annotations

import warnings

import numpy as np

from dawn_data.export.lerobot_format import QUANTILES

VIDEO_SAMPLES = 100  # frames per episode, evenly spaced (all of them in shorter episodes)
DOWNSAMPLE_FROM = 300  # images this large or larger are strided down to about 150 px
DOWNSAMPLE_TO = 150


def _quantile_keys() -> list[str]:
    return [f"q{int(q * 100):02d}" for q in QUANTILES]


def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """values (N,) or (N, D) -> stats with (1,) or (D,) arrays; count is (1,) = N."""
    arr = np.asarray(values, dtype=np.float64)
    arr = arr.reshape(len(arr), -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN dimensions stay NaN
        stats = {
            "min": np.nanmin(arr, axis=0),
            "max": np.nanmax(arr, axis=0),
            "mean": np.nanmean(arr, axis=0),
            "std": np.nanstd(arr, axis=0),
            "count": np.array([len(arr)], dtype=np.int64),
        }
        for key, q in zip(_quantile_keys(), QUANTILES):
            stats[key] = np.nanquantile(arr, q, axis=0)
    return stats


def sample_positions(num_frames: int, samples: int = VIDEO_SAMPLES) -> list[int]:
    """Evenly spaced frame positions of an episode whose pixels enter the video statistics."""
    n = min(num_frames, samples)
    return np.unique(np.round(np.linspace(0, num_frames - 1, n)).astype(int)).tolist()


def video_stats(frames: np.ndarray, num_frames: int) -> dict[str, np.ndarray]:
    """frames (S, H, W, 3) uint8, a sample of an episode of `num_frames` -> (3, 1, 1) stats in [0, 1]."""
    h, w = frames.shape[1:3]
    if max(h, w) >= DOWNSAMPLE_FROM:
        step = int(max(h, w) / DOWNSAMPLE_TO)
        frames = frames[:, ::step, ::step]
    pixels = frames.reshape(-1, 3).astype(np.float64) / 255.0
    stats = {
        "min": pixels.min(axis=0),
        "max": pixels.max(axis=0),
        "mean": pixels.mean(axis=0),
        "std": pixels.std(axis=0),
    }
    for key, q in zip(_quantile_keys(), QUANTILES):
        stats[key] = np.quantile(pixels, q, axis=0)
    out = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([num_frames], dtype=np.int64)
    return out


def combine(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stats of a union from the stats of its parts (weighted by count)."""
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    shape = (-1,) + (1,) * parts[0]["mean"].ndim
    w = (counts / counts.sum()).reshape(shape)
    means = np.stack([p["mean"] for p in parts])
    mean = (w * means).sum(axis=0)
    var = (w * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(axis=0)
    out = {
        "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
        "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.array([int(counts.sum())], dtype=np.int64),
    }
    for key, q in zip(_quantile_keys(), QUANTILES):
        stacked = np.stack([p[key] for p in parts])
        out[key] = stacked.min(axis=0) if q <= 0.5 else stacked.max(axis=0)
    return out


def to_json(stats: dict[str, np.ndarray]) -> dict[str, list]:
    """Arrays -> nested lists (NaN stays NaN: LeRobot reads stats.json with Python's json)."""
    return {k: np.asarray(v).tolist() for k, v in stats.items()}
