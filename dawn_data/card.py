"""The Hugging Face dataset card (README.md) of a unified dataset.

Its YAML header declares one `datasets` configuration per table, so that
`datasets.load_dataset(DATASET_FOLDER, "frames")` (or "logs", "windows") reads the Parquet files
directly; the body documents the layout for a person opening the folder or its Hub page. The card is
rewritten whenever the set of tables changes: when a dataset is published and when a window index
is built.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from dawn_data.dataset import windows_filename

CARD_NAME = "README.md"
# `datasets` names the one split of a configuration that lists no splits "train"; these tables hold
# every split (their `split` column says which), so the split is named for what it holds ("all" is
# taken: `datasets` reserves it for the union of all splits).
ALL_ROWS = "full"
DEFAULT_WINDOWS = windows_filename(4, 12, 1)
_INDEX = re.compile(r"^windows-h(\d+)-f(\d+)-s(\d+)\.parquet$")


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(str(value))  # a double-quoted JSON string is a valid YAML scalar


def to_yaml(value: Any, indent: int = 0) -> str:
    """Block-style YAML for nested dicts / lists of scalars (enough for a card header)."""
    pad = " " * indent
    lines: list[str] = []
    if isinstance(value, dict):
        for key, item in value.items():
            if isinstance(item, (dict, list)) and item:
                lines.append(f"{pad}{key}:")
                lines.append(to_yaml(item, indent + (0 if isinstance(item, list) else 2)))
            else:
                lines.append(f"{pad}{key}: {_scalar(item) if not isinstance(item, (dict, list)) else '[]'}")
    elif isinstance(value, list):
        for item in value:
            if isinstance(item, dict):
                body = to_yaml(item, indent + 2).splitlines()
                lines.append(f"{pad}- {body[0].lstrip()}")
                lines.extend(body[1:])
            else:
                lines.append(f"{pad}- {_scalar(item)}")
    else:
        lines.append(pad + _scalar(value))
    return "\n".join(lines)


def write_card(path: Path, header: dict[str, Any], body: str) -> None:
    """README.md = `---` YAML header `---` + Markdown body, written to a temporary sibling first."""
    text = f"---\n{to_yaml(header)}\n---\n\n{body.strip()}\n"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def window_indexes(root: Path) -> list[str]:
    """The window index files of a dataset, the default (4 history, 12 future, stride 1) first."""
    names = sorted(p.name for p in (root / "index").glob("windows-*.parquet") if _INDEX.match(p.name))
    return sorted(names, key=lambda n: n != DEFAULT_WINDOWS)


def card_configs(root: Path) -> list[dict[str, Any]]:
    """The `configs` entries: frames (default), logs, and windows for each window index."""

    def config(name: str, pattern: str, default: bool = False) -> dict[str, Any]:
        entry: dict[str, Any] = {"config_name": name, "data_files": [{"split": ALL_ROWS, "path": pattern}]}
        if default:
            entry["default"] = True
        return entry

    configs = [config("frames", "data/frames-*.parquet", default=True), config("logs", "meta/logs.parquet")]
    indexes = window_indexes(root)
    if indexes:
        # "windows" is the default index (or the only one); each index also has a config of its own.
        configs.append(config("windows", f"index/{indexes[0]}"))
        if len(indexes) > 1:
            configs += [config(name[: -len(".parquet")], f"index/{name}") for name in indexes]
    return configs


def _body(root: Path, info: dict[str, Any]) -> str:
    splits = ", ".join(
        f"{k} {v['logs']} logs / {v['frames']} frames" for k, v in sorted(info["splits"].items())
    )
    indexes = window_indexes(root)
    windows = (
        "\n".join(f"- `index/{name}`" for name in indexes) if indexes else "- none yet (`dawn-data index`)"
    )
    return f"""
# Unified driving dataset

Converted from {", ".join(info["sources"])} by dawn-data {info["converter_version"]}
(schema version {info["schema_version"]}).

- {info["num_logs"]} logs, {info["num_frames"]} frames at {info["fps"]:g} Hz
- front camera video {info["image_width"]}x{info["image_height"]} ({", ".join(info["cameras"])})
- splits: {splits or "none"}

## Tables (configurations of this card)

- `frames` (default): `data/frames-*.parquet`, one row per frame, sorted by (log_id, frame_index): ego
  pose in the global frame, ego-frame dynamics, driving command, 3D agent boxes, caption, and the
  frame's `split`.
- `logs`: `meta/logs.parquet`, one row per log: source, split, duration, map, camera calibration.
- `windows`: sliding-window indexes (history + future frames, all inside one log):
{windows}

Each table has every split in it (the Hugging Face split is called `{ALL_ROWS}`); filter on its
`split` column for train, val or test.

```python
import datasets
frames = datasets.load_dataset("path/to/this/folder", "frames", split="{ALL_ROWS}")
val = frames.filter(lambda row: row["split"] == "val")
```

## Other files

- `meta/info.json`: frame rate, image size, cameras and their calibration, counts, splits.
- `videos/CAMERA/LOG_ID.mp4`: H.264, frame k of a log is frame k of its video.
- `maps/LOG_ID.parquet`: map polygons (WKB) of a log with a `layer` column, where the source has a map.

Units, frames of reference and where each column comes from (measured, derived from the past, or
derived from the future) are in the schema files the toolkit ships (`schemas/*.json`) and in the Parquet
field metadata.
"""


def write_dataset_card(root: str | Path) -> Path:
    """Write README.md into the dataset folder `root` from its meta/info.json and index/."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
    header = {"tags": ["driving", "autonomous-driving", "dawn"], "configs": card_configs(root)}
    path = root / CARD_NAME
    write_card(path, header, _body(root, info))
    return path


def card_problems(root: str | Path) -> list[str]:
    """What `dawn-data validate` reports about the card: missing, or not naming every table."""
    path = Path(root) / CARD_NAME
    if not path.exists():
        return [f"{path}: missing (the dataset card; `dawn-data index` writes it anew)"]
    text = path.read_text(encoding="utf-8")
    missing = [
        c["config_name"]
        for c in card_configs(Path(root))
        if f"config_name: {_scalar(c['config_name'])}" not in text
        or f"path: {_scalar(c['data_files'][0]['path'])}" not in text
    ]
    if missing:
        return [f"{path}: configs {missing} missing or stale (`dawn-data index` writes the card anew)"]
    return []
