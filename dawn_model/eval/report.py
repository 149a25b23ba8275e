"""Results tables: a {method: {metric: value}} dict written as JSON and as a Markdown table.

Methods are rows, metrics columns (in first-seen order unless given). Both files are written to
temporary siblings and renamed into place, so a reader never sees a half-written report.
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


def markdown_table(results: Results, columns: Sequence[str] | None = None, digits: int = 2) -> str:
    """The table as GitHub Markdown: one row per method, one column per metric."""
    cols = list(columns) if columns is not None else metric_columns(results)
    lines = ["| method | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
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
) -> tuple[Path, Path]:
    """Write OUT.json and OUT.md (OUT without suffix); returns both paths.

    The JSON holds {"title", "columns", "results", "notes", "meta"}; the Markdown a heading, the
    table and the notes as a list.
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
    json_path, md_path = stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".md")
    text = (f"# {title}\n\n" if title else "") + markdown_table(results, cols, digits)
    if notes:
        text += "\n" + "".join(f"- {n}\n" for n in notes)
    write_text_atomic(json_path, json.dumps(payload, indent=2, allow_nan=True) + "\n")
    write_text_atomic(md_path, text)
    return json_path, md_path


def read_report(path: str | Path) -> dict[str, Any]:
    """The JSON payload written by `write_report`."""
    return json.loads(Path(path).read_text(encoding="utf-8"))
