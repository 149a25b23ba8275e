"""pyarrow schemas built from the JSON files in schemas/ — the single source of truth.

Type grammar of a field's "type": a primitive name ("string", "int8" ... "float64", "bool", "binary"),
{"list": TYPE} or {"struct": [FIELD, ...]}. Nullability comes from each field's "nullable".
"""

from __future__ import annotations

import json
import os
from functools import cache
from pathlib import Path
from typing import Any

import pyarrow as pa

from dawn_data.resources import shipped_dir

SCHEMA_VERSION = 1

_PRIMITIVES = {
    "string": pa.string(),
    "bool": pa.bool_(),
    "binary": pa.binary(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
}


def schemas_dir() -> Path:
    """The schemas/ folder: $DAWN_SCHEMAS, else the one shipped with the package (`dawn_data.resources`)."""
    env = os.environ.get("DAWN_SCHEMAS")
    if env:
        return Path(env)
    import dawn_data

    return shipped_dir(dawn_data.__file__, "schemas")


@cache
def schema_document(name: str) -> dict[str, Any]:
    """The parsed schemas/NAME.json."""
    path = schemas_dir() / f"{name}.json"
    with open(path, encoding="utf-8") as f:
        doc = json.load(f)
    if doc.get("version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema version {doc.get('version')} != {SCHEMA_VERSION}")
    return doc


def _arrow_type(spec: Any) -> pa.DataType:
    if isinstance(spec, str):
        return _PRIMITIVES[spec]
    if "list" in spec:
        return pa.list_(_arrow_type(spec["list"]))
    if "struct" in spec:
        return pa.struct([_arrow_field(f) for f in spec["struct"]])
    raise ValueError(f"unknown schema type {spec!r}")


def _arrow_field(field: dict[str, Any]) -> pa.Field:
    meta = {"unit": field.get("unit") or "", "description": field.get("description", "")}
    return pa.field(field["name"], _arrow_type(field["type"]), nullable=field["nullable"], metadata=meta)


@cache
def arrow_schema(name: str) -> pa.Schema:
    """The pyarrow schema of table `name` (frames, logs, maps, windows)."""
    doc = schema_document(name)
    return pa.schema([_arrow_field(f) for f in doc["fields"]], metadata={"schema": name, "version": "1"})


def provenance(source: str) -> dict[str, list[str]]:
    """Column -> provenance kinds (measured, causal, future, identifier, absent) of the frames table
    for `source`, as schemas/frames.json states them; empty for a source the schema does not list."""
    out = {}
    for f in schema_document("frames")["fields"]:
        kinds = f.get("provenance", {}).get(source)
        if kinds is not None:
            out[f["name"]] = list(kinds)
    return out


def command_convention(source: str) -> str | None:
    """How `source`'s driving command is obtained (schemas/frames.json), None if not stated."""
    for f in schema_document("frames")["fields"]:
        if f["name"] == "driving_command":
            return f.get("convention", {}).get(source)
    return None


def field_names(name: str) -> list[str]:
    return [f["name"] for f in schema_document(name)["fields"]]


def sort_keys(name: str) -> list[str]:
    return list(schema_document(name).get("sort_by", []))
