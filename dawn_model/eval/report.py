"""Results tables: a {method: {metric: value}} dict written as JSON and as a Markdown table.

Methods are rows, metrics columns (in first-seen order unless given). Both files are written to
temporary siblings and renamed into place, so a reader never sees a half-written report.
`nuscenes_report` gives the title, columns, notes and metadata of a nuScenes-protocol report.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dawn_data.staging import write_text_atomic

Results = Mapping[str, Mapping[str, float]]


def metric_columns(results: Results) -> list[str]:
    """Every metric name in the order it first appears."""
    seen: dict[str, None] = {}
    for row in results.values():
        for k in row:
            seen.setdefault(k, None)
    return list(seen)


def _cell(value: Any, digits: int) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, (int, float)):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(
    results: Results,
    columns: Sequence[str] | None = None,
    digits: int = 2,
    labels: Mapping[str, str] | None = None,
) -> str:
    """The table as GitHub Markdown: one row per method, one column per metric (headed by its label)."""
    cols = list(columns) if columns is not None else metric_columns(results)
    heads = [(labels or {}).get(c, c) for c in cols]
    lines = ["| method | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(cols)]
    for method, row in results.items():
        lines.append(f"| {method} | " + " | ".join(_cell(row.get(c), digits) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def write_report(
    results: Results,
    out: str | Path,
    title: str | None = None,
    columns: Sequence[str] | None = None,
    notes: Sequence[str] = (),
    digits: int = 2,
    meta: Mapping[str, Any] | None = None,
    labels: Mapping[str, str] | None = None,
    sections: Mapping[str, Results] | None = None,
) -> tuple[Path, Path]:
    """Write OUT.json and OUT.md (OUT without suffix); returns both paths.

    The JSON holds {"title", "columns", "results", "notes", "meta"} and, with `sections` (e.g. the
    metrics per scenario family), "sections": {name: results}; the Markdown a heading, the table
    (columns headed by `labels` where given), one sub-headed table per section and the notes as a list.
    """
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".json", ".md") else out
    cols = list(columns) if columns is not None else metric_columns(results)
    payload = {
        "title": title,
        "columns": cols,
        "results": {m: {k: row[k] for k in row} for m, row in results.items()},
        "notes": list(notes),
        "meta": dict(meta or {}),
    }
    if sections:
        payload["sections"] = {
            name: {m: dict(row) for m, row in rows.items()} for name, rows in sections.items()
        }
    json_path, md_path = stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".md")
    text = (f"# {title}\n\n" if title else "") + markdown_table(results, cols, digits, labels)
    for name, rows in (sections or {}).items():
        text += f"\n## {name}\n\n" + markdown_table(rows, None, digits, labels)
    if notes:
        text += "\n" + "".join(f"- {n}\n" for n in notes)
    write_text_atomic(json_path, json.dumps(payload, indent=2, allow_nan=True) + "\n")
    write_text_atomic(md_path, text)
    return json_path, md_path


def read_report(path: str | Path) -> dict[str, Any]:
    """The JSON payload written by `write_report`."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


# ---------------------------------------------------------------------------------------------
# nuScenes protocol

NUSCENES_HORIZONS = ("1s", "2s", "3s", "avg")
COLLISION_NOTES = {
    "geometric": "the true footprints: cells whose centre lies inside a road user's box (vehicles, "
    "pedestrians, cyclists), the ego's 32 cell centres read from the cells that contain them, points "
    "off the grid free",
    "stp3": "ST-P3's grid, exactly: vehicle.* and human.* boxes filled with cv2.fillPoly on rounded "
    "corners, the footprint's cells truncated and clamped onto the border; its collision zone sits "
    "about 0.5 m behind and 0.5 m right of the true one",
    "uniad": "UniAD's grid, exactly: vehicle boxes only (no pedestrians), filled and looked up as "
    "ST-P3 does but with the lateral axis the other way round: its zone sits about 0.5 m behind and "
    "0.5 m left of the true one",
}


def nuscenes_columns(collision: Sequence[str] = ("geometric",)) -> list[str]:
    """L2 and each collision mode's rates, UniAD convention first, then ST-P3's."""
    cols = []
    for conv in ("uniad", "stp3"):
        cols += [f"{conv}/L2@{h}" for h in NUSCENES_HORIZONS]
        for i, mode in enumerate(collision):
            suffix = "" if i == 0 else f" [{mode}]"
            cols += [f"{conv}/Col@{h}{suffix}" for h in NUSCENES_HORIZONS]
    return [*cols, "samples", "Lat. (ms)"]


def nuscenes_report(
    results: Results,
    scenes: Sequence[Any],
    notes: Sequence[str] = (),
    collision: Sequence[str] = ("geometric",),
    partial_futures: str = "drop",
) -> dict[str, Any]:
    """write_report's title, columns, labels, notes and meta for a nuScenes-protocol table.

    The title names the collision mode(s) and the partial-futures convention; the notes say what
    each mode checks and how many windows each convention keeps.
    """
    from dawn_model.eval.nuscenes_metrics import samples_kept

    kept = samples_kept(scenes)
    primary = collision[0]
    labels = {}
    if len(collision) > 1:  # name the mode of the plain columns too
        labels = {c: f"{c} [{primary}]" for c in nuscenes_columns(collision[:1]) if "/Col@" in c}
    out = list(notes) + [
        "L2 in m, collision rates in %; uniad/: the value at t, stp3/: the mean over the steps up to t, "
        "avg: the mean of the 1, 2 and 3 s values.",
        *(f"Collision mode {m}: {COLLISION_NOTES[m]}." for m in collision),
        f"Partial futures: {partial_futures}; {kept[partial_futures]} of {len(scenes)} windows scored "
        f"(drop keeps those with all 6 future poses: {kept['drop']}; uniad keeps all: {kept['uniad']}).",
    ]
    title = (
        f"nuScenes open-loop planning (collision: {', '.join(collision)}; partial futures: {partial_futures})"
    )
    meta = {
        "protocol": "nuscenes",
        "collision": list(collision),
        "partial_futures": partial_futures,
        "samples_kept": kept,
    }
    return {
        "title": title,
        "columns": nuscenes_columns(collision),
        "labels": labels,
        "notes": out,
        "meta": meta,
    }
