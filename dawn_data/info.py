"""`dawn-data info`: a summary of a dataset, as text or as JSON (`--json`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import polars as pl

from dawn_data.dataset import Dataset


def _disk_use(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024:
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def summary(root: str | Path) -> dict[str, Any]:
    """Counts, durations, splits, indexes and disk use of a dataset, as plain JSON-ready values."""
    ds = Dataset(root)
    info, logs = ds.info, ds.logs
    durations = logs["duration_s"]
    by_split = logs.group_by("split").agg(pl.len().alias("logs"), pl.col("num_frames").sum().alias("frames"))
    disk = {d: _disk_use(ds.root / d) for d in ("data", "videos", "maps", "index", "meta")}
    return {
        "dataset": str(ds.root),
        "schema_version": info["schema_version"],
        "converter_version": info["converter_version"],
        "sources": list(info["sources"]),
        "fps": info["fps"],
        "image_size": [info["image_width"], info["image_height"]],
        "cameras": list(info["cameras"]),
        "logs": logs.height,
        "frames": info["num_frames"],
        "duration_s": float(durations.sum()) if logs.height else 0.0,
        "log_duration_s": (
            {"min": durations.min(), "median": durations.median(), "max": durations.max()}
            if logs.height
            else None
        ),
        "logs_with_maps": int(logs["has_map"].sum()) if logs.height else 0,
        "splits": {
            r["split"]: {"logs": r["logs"], "frames": r["frames"]} for r in by_split.sort("split").to_dicts()
        },
        "indexes": {
            path.name: pl.scan_parquet(path).select(pl.len()).collect().item()
            for path in sorted((ds.root / "index").glob("*.parquet"))
        },
        "disk_bytes": {"total": _disk_use(ds.root), **disk},
        "skipped_logs": dict(info.get("skipped_logs") or {}),
    }


def describe(root: str | Path) -> str:
    """`summary` as aligned text lines."""
    s = summary(root)
    lines = [
        f"dataset      {s['dataset']}",
        f"schema       v{s['schema_version']} (converter {s['converter_version']})",
        f"sources      {', '.join(s['sources'])}",
        f"video        {s['fps']:g} Hz, {s['image_size'][0]}x{s['image_size'][1]}, "
        f"cameras {', '.join(s['cameras'])}",
        f"logs         {s['logs']}, frames {s['frames']}, {s['duration_s'] / 60:.1f} min in all",
    ]
    if s["log_duration_s"]:
        d = s["log_duration_s"]
        lines.append(
            f"log length   min {d['min']:.1f} s, median {d['median']:.1f} s, "
            f"max {d['max']:.1f} s; {s['logs_with_maps']} logs with maps"
        )
    for split, row in s["splits"].items():
        lines.append(f"split {split:<6} {row['logs']} logs, {row['frames']} frames")
    for name, count in s["indexes"].items():
        lines.append(f"index        {name}: {count} windows")
    disk = s["disk_bytes"]
    parts = ", ".join(f"{d} {_human(disk[d])}" for d in ("data", "videos", "maps", "index", "meta"))
    per_k = disk["total"] / max(s["frames"], 1) * 1000
    lines.append(f"disk         {_human(disk['total'])} ({parts}); {_human(per_k)} per 1,000 frames")
    skipped = s["skipped_logs"]
    if skipped:
        lines.append(
            f"skipped      {len(skipped)} logs at conversion: "
            + "; ".join(f"{k}: {v}" for k, v in skipped.items())
        )
    return "\n".join(lines)
