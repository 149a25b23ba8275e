"""Latent cache (docs/architecture.md, "Latent caches"): encoder or resampler latents of every window,
memory-mapped.

Layout::

    CACHE/manifest.json               level, dataset fingerprint, checkpoint sha256, model configuration,
                                      storage dtype, per-window array shapes, shard plan, completeness
    CACHE/index.parquet               window_id, log_id, anchor_frame, split -> (shard, row)
    CACHE/shards/shard-NNNNN.safetensors
    CACHE/checkpoint/                 only for a cache made straight from pretrained V-JEPA 2 weights: the
                                      stage-0 training checkpoint the latents were made with

Levels: ``encoder`` stores ``dense`` (N, D), the student encoder's tokens of the window's context clip
(stage 2); ``resampler`` stores ``z`` (Nz, D), the student latents of the context clip, and ``z_target``
(F, Nz, D), the teacher latents of the clips ending at each of the F future frames (stages 3 and 4).

Shards are standard safetensors files (any safetensors reader opens them; bf16 is stored as BF16), written
here without torch so that ``dawn_data`` never needs it. The plan is a pure function of the window index
and the shard size: window i always lands in shard ``i // shard_size``, row ``i % shard_size``, so the
index does not depend on how many processes wrote the shards. A shard is written to a temporary sibling
and renamed, and carries the plan's fingerprint in its metadata: a resumed run skips shards that carry it
and rewrites everything else. Reading maps each shard once and copies out only the rows asked for.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.schema import arrow_schema
from dawn_data.staging import atomic_path, temporary_sibling
from dawn_data.writer import write_json_atomic, write_table_atomic

FORMAT = "dawn-latent-cache"
VERSION = 1
LEVELS = {"encoder": ("dense",), "resampler": ("z", "z_target")}
# storage name -> (safetensors dtype tag, NumPy dtype of the stored bits)
DTYPES = {"bf16": ("BF16", np.uint16), "fp16": ("F16", np.float16), "fp32": ("F32", np.float32)}
INDEX_SCHEMA = arrow_schema("latent_index")
DEFAULT_SHARD_BYTES = 256 << 20


# bf16 ---------------------------------------------------------------------------------------------------
def to_bf16_bits(x: np.ndarray) -> np.ndarray:
    """float32 -> bfloat16 bit patterns (uint16), rounding to nearest even like torch's conversion."""
    u = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32).astype(np.uint64)
    rounded = ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)
    return np.where(np.isnan(x), np.uint16(0x7FC0), rounded)


def from_bf16_bits(bits: np.ndarray) -> np.ndarray:
    """bfloat16 bit patterns (uint16) -> float32 (exact)."""
    return (np.asarray(bits, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)


def encode(x: np.ndarray, dtype: str) -> np.ndarray:
    if dtype == "bf16":
        return to_bf16_bits(x)
    return np.ascontiguousarray(x, dtype=DTYPES[dtype][1])


def decode(stored: np.ndarray, dtype: str) -> np.ndarray:
    if dtype == "bf16":
        return from_bf16_bits(stored)
    return np.asarray(stored, dtype=np.float32)


# safetensors without torch --------------------------------------------------------------------------------
def write_safetensors(
    path: Path, arrays: dict[str, tuple[np.ndarray, str]], metadata: dict[str, str]
) -> None:
    """Write ``name -> (stored bits, dtype tag)`` as a safetensors file at ``path`` (atomically)."""
    header: dict[str, Any] = {"__metadata__": metadata}
    offset = 0
    for name in sorted(arrays):
        data, tag = arrays[name]
        header[name] = {
            "dtype": tag,
            "shape": list(data.shape),
            "data_offsets": [offset, offset + data.nbytes],
        }
        offset += data.nbytes
    blob = json.dumps(header, separators=(",", ":")).encode("utf-8")
    blob += b" " * (-len(blob) % 8)  # the data buffer starts 8-byte aligned
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for name in sorted(arrays):
            f.write(np.ascontiguousarray(arrays[name][0]).tobytes())


def read_safetensors_header(path: Path) -> tuple[dict[str, Any], int]:
    """(header, byte offset of the data buffer) of a safetensors file."""
    try:
        with open(path, "rb") as f:
            raw = f.read(8)
            if len(raw) != 8:
                raise DawnDataError(path, "truncated safetensors file")
            (n,) = struct.unpack("<Q", raw)
            if n > 100 << 20:
                raise DawnDataError(path, f"implausible safetensors header size {n}")
            header = json.loads(f.read(n).decode("utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DawnDataError(path, f"not a readable safetensors file: {e}") from None
    return header, 8 + n


# identity ------------------------------------------------------------------------------------------------
def dataset_fingerprint(dataset: Dataset, windows_name: str) -> str:
    """sha256 naming the windows a cache covers: the corpus, its frames and the window index used."""
    path = dataset.root / "index" / windows_name
    if not path.exists():
        raise DawnDataError(path, "window index not built; run `dawn-data index` first")
    ids = pl.read_parquet(path, columns=["window_id"])["window_id"].to_list()
    info = dataset.info
    payload = {
        "source_fingerprint": info.get("source_fingerprint"),
        "num_logs": info.get("num_logs"),
        "num_frames": info.get("num_frames"),
        "fps": info.get("fps"),
        "image": [info.get("image_width"), info.get("image_height")],
        "windows": windows_name,
        "window_ids": hashlib.sha256("\n".join(ids).encode()).hexdigest(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


# plan ----------------------------------------------------------------------------------------------------
@dataclass
class CachePlan:
    """What a cache holds and where every window goes."""

    level: str
    dataset_path: str
    dataset_fingerprint: str
    windows_name: str
    windows: pl.DataFrame  # the window index, in index order
    shapes: dict[str, tuple[int, ...]]  # array name -> per-window shape
    dtype: str
    shard_size: int
    checkpoint: dict[str, Any]  # {"path": ..., "sha256": ...}
    model_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"unknown cache level {self.level!r}; known: {', '.join(LEVELS)}")
        if set(self.shapes) != set(LEVELS[self.level]):
            raise ValueError(f"a {self.level} cache stores {LEVELS[self.level]}, got {sorted(self.shapes)}")
        if self.dtype not in DTYPES:
            raise ValueError(f"unknown storage dtype {self.dtype!r}; known: {', '.join(DTYPES)}")
        if self.shard_size < 1:
            raise ValueError("shard_size must be >= 1")

    @property
    def identity(self) -> dict[str, Any]:
        """Everything that decides the bytes of the shards."""
        return {
            "level": self.level,
            "dataset_fingerprint": self.dataset_fingerprint,
            "checkpoint_sha256": self.checkpoint.get("sha256"),
            "dtype": self.dtype,
            "shapes": {k: list(v) for k, v in sorted(self.shapes.items())},
            "shard_size": self.shard_size,
            "windows": self.windows.height,
        }

    @property
    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.identity, sort_keys=True).encode()).hexdigest()

    @property
    def num_shards(self) -> int:
        return -(-self.windows.height // self.shard_size)

    def shard_rows(self, shard: int) -> tuple[int, int]:
        """[start, stop) of a shard's windows in index order."""
        start = shard * self.shard_size
        return start, min(start + self.shard_size, self.windows.height)

    def shard_windows(self, shard: int) -> pl.DataFrame:
        start, stop = self.shard_rows(shard)
        return self.windows.slice(start, stop - start)

    def shards_of_rank(self, rank: int, world: int) -> list[int]:
        return list(range(rank, self.num_shards, world))

    def bytes_per_window(self) -> int:
        item = np.dtype(DTYPES[self.dtype][1]).itemsize
        return sum(int(np.prod(s)) * item for s in self.shapes.values())

    def manifest(self, complete: bool) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "level": self.level,
            "dataset": {
                "path": self.dataset_path,
                "fingerprint": self.dataset_fingerprint,
                "windows_index": self.windows_name,
                "num_windows": self.windows.height,
            },
            "checkpoint": self.checkpoint,
            "model_config": self.model_config,
            "dtype": self.dtype,
            "shapes": {k: list(v) for k, v in sorted(self.shapes.items())},
            "shard_size": self.shard_size,
            "num_shards": self.num_shards,
            "plan_fingerprint": self.fingerprint,
            "complete": complete,
            "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }


def shard_size_for(
    shapes: dict[str, tuple[int, ...]], dtype: str, target_bytes: int = DEFAULT_SHARD_BYTES
) -> int:
    """Windows per shard so that a shard is about ``target_bytes``."""
    item = np.dtype(DTYPES[dtype][1]).itemsize
    per_window = sum(int(np.prod(s)) * item for s in shapes.values())
    return max(1, target_bytes // max(1, per_window))


def shard_path(cache: Path, shard: int) -> Path:
    return Path(cache) / "shards" / f"shard-{shard:05d}.safetensors"


# writing -------------------------------------------------------------------------------------------------
def _describe_mismatch(old: dict[str, Any], plan: CachePlan) -> str:
    new = plan.manifest(False)
    parts = []
    if old.get("level") != plan.level:
        parts.append(f"level {old.get('level')!r} vs {plan.level!r}")
    if old.get("dataset", {}).get("fingerprint") != plan.dataset_fingerprint:
        parts.append(
            f"dataset fingerprint {str(old.get('dataset', {}).get('fingerprint'))[:12]} vs "
            f"{plan.dataset_fingerprint[:12]} ({plan.dataset_path})"
        )
    if old.get("checkpoint", {}).get("sha256") != plan.checkpoint.get("sha256"):
        parts.append(
            f"checkpoint sha256 {str(old.get('checkpoint', {}).get('sha256'))[:12]} vs "
            f"{str(plan.checkpoint.get('sha256'))[:12]} ({plan.checkpoint.get('path')})"
        )
    for key in ("dtype", "shapes", "shard_size"):
        if old.get(key) != new[key]:
            parts.append(f"{key} {old.get(key)!r} vs {new[key]!r}")
    return "; ".join(parts) or "plan differs"


def shard_is_complete(cache: Path, plan: CachePlan, shard: int) -> bool:
    path = shard_path(cache, shard)
    if not path.exists():
        return False
    try:
        header, data_start = read_safetensors_header(path)
    except DawnDataError:
        return False
    meta = header.get("__metadata__", {})
    if meta.get("plan_fingerprint") != plan.fingerprint or meta.get("shard") != str(shard):
        return False
    start, stop = plan.shard_rows(shard)
    end = 0
    for name, shape in plan.shapes.items():
        entry = header.get(name)
        if entry is None or entry["shape"] != [stop - start, *shape]:
            return False
        end = max(end, entry["data_offsets"][1])
    return path.stat().st_size == data_start + end


def open_for_writing(
    cache: str | Path, plan: CachePlan, rank: int = 0, world: int = 1, overwrite: bool = False
) -> list[int]:
    """Prepare ``cache`` for ``plan``; returns the shards of this rank that still need writing.

    A cache made from another dataset, checkpoint, level or dtype is refused (or, with ``overwrite``, its
    stale shards are rewritten). Rank 0 writes the manifest; every rank only touches its own shards.
    """
    cache = Path(cache)
    manifest_path = cache / "manifest.json"
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise DawnDataError(manifest_path, f"invalid JSON: {e}") from None
        if old.get("plan_fingerprint") != plan.fingerprint and not overwrite:
            raise DawnDataError(
                cache,
                "holds a latent cache of different inputs ("
                + _describe_mismatch(old, plan)
                + "); choose a new --out or pass --overwrite",
            )
    elif cache.exists() and any(p.name not in ("shards", "checkpoint") for p in cache.iterdir()):
        raise DawnDataError(cache, "exists and is not a latent cache; choose a new --out")
    (cache / "shards").mkdir(parents=True, exist_ok=True)
    if rank == 0:
        old_manifest = json.loads(manifest_path.read_text(encoding="utf-8")) if manifest_path.exists() else {}
        if not (old_manifest.get("plan_fingerprint") == plan.fingerprint and old_manifest.get("complete")):
            write_json_atomic(plan.manifest(complete=False), manifest_path)
    mine = plan.shards_of_rank(rank, world)
    for shard in mine:  # partial writes of a killed run
        temporary_sibling(shard_path(cache, shard)).unlink(missing_ok=True)
    return [s for s in mine if not shard_is_complete(cache, plan, s)]


def write_shard(cache: str | Path, plan: CachePlan, shard: int, arrays: dict[str, np.ndarray]) -> Path:
    """Store the float arrays of one shard's windows (rows in index order) in the plan's dtype."""
    start, stop = plan.shard_rows(shard)
    stored = {}
    for name, shape in plan.shapes.items():
        a = arrays.get(name)
        if a is None or tuple(a.shape) != (stop - start, *shape):
            got = None if a is None else tuple(a.shape)
            raise ValueError(f"shard {shard}: {name} must be {(stop - start, *shape)}, got {got}")
        stored[name] = (encode(a, plan.dtype), DTYPES[plan.dtype][0])
    wids = plan.windows["window_id"]
    meta = {
        "format": FORMAT,
        "plan_fingerprint": plan.fingerprint,
        "shard": str(shard),
        "first_window": wids[start],
        "last_window": wids[stop - 1],
    }
    path = shard_path(cache, shard)
    write_safetensors(path, stored, meta)
    return path


def finalize(cache: str | Path, plan: CachePlan) -> Path:
    """After every shard is written: the index and the completed manifest."""
    cache = Path(cache)
    missing = [s for s in range(plan.num_shards) if not shard_is_complete(cache, plan, s)]
    if missing:
        raise DawnDataError(
            cache,
            f"{len(missing)} of {plan.num_shards} shards are missing or incomplete "
            f"(first: {shard_path(cache, missing[0]).name}); run the command again",
        )
    n = plan.windows.height
    pos = np.arange(n)
    w = plan.windows
    table = pa.table(
        {
            "window_id": w["window_id"].to_list(),
            "log_id": w["log_id"].to_list(),
            "anchor_frame": w["anchor_frame"].cast(pl.Int32).to_list(),
            "split": w["split"].to_list(),
            "shard": (pos // plan.shard_size).astype(np.int32),
            "row": (pos % plan.shard_size).astype(np.int32),
        },
        schema=INDEX_SCHEMA,
    )
    write_table_atomic(table, cache / "index.parquet")
    write_json_atomic(plan.manifest(complete=True), cache / "manifest.json")
    return cache


# reading -------------------------------------------------------------------------------------------------
class LatentCache:
    """A finished cache, memory-mapped. ``read("z", positions)`` -> float32 (len, Nz, D).

    Positions are rows of ``index`` (index order). Maps open lazily per process, so a cache object can be
    handed to DataLoader workers.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        manifest_path = self.path / "manifest.json"
        if not manifest_path.exists():
            raise DawnDataError(self.path, "not a latent cache (manifest.json is missing)")
        try:
            self.manifest: dict[str, Any] = json.loads(manifest_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise DawnDataError(manifest_path, f"invalid JSON: {e}") from None
        if self.manifest.get("format") != FORMAT or self.manifest.get("version") != VERSION:
            raise DawnDataError(manifest_path, f"not a version {VERSION} {FORMAT} manifest")
        if not self.manifest.get("complete"):
            raise DawnDataError(
                self.path, "latent cache is incomplete; run `dawn-data cache-latents` again to finish it"
            )
        self.index = pl.read_parquet(self.path / "index.parquet")
        self.shard_size = int(self.manifest["shard_size"])
        self._maps: dict[tuple[int, str], np.memmap] = {}

    level = property(lambda self: self.manifest["level"])
    dtype = property(lambda self: self.manifest["dtype"])

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v) for k, v in self.manifest["shapes"].items()}

    @property
    def dataset_path(self) -> Path:
        return Path(self.manifest["dataset"]["path"])

    @property
    def checkpoint_sha256(self) -> str:
        return self.manifest["checkpoint"]["sha256"]

    def __len__(self) -> int:
        return self.index.height

    def check(
        self, level: str | None = None, dataset: Dataset | None = None, checkpoint_sha256: str | None = None
    ) -> None:
        """Refuse a cache that does not belong to the given level, dataset or checkpoint."""
        if level is not None and self.level != level:
            raise DawnDataError(
                self.path, f"holds {self.level}-level latents; this needs a {level}-level cache"
            )
        if dataset is not None:
            fp = dataset_fingerprint(dataset, self.manifest["dataset"]["windows_index"])
            if fp != self.manifest["dataset"]["fingerprint"]:
                made_from = self.manifest["dataset"]
                raise DawnDataError(
                    self.path,
                    f"was built from another dataset (fingerprint {made_from['fingerprint'][:12]}, "
                    f"{made_from['path']}) than {dataset.root} (fingerprint {fp[:12]}); "
                    "rebuild it with `dawn-data cache-latents`",
                )
        if checkpoint_sha256 is not None and checkpoint_sha256 != self.checkpoint_sha256:
            raise DawnDataError(
                self.path,
                f"was built with checkpoint sha256 {self.checkpoint_sha256[:12]} "
                f"({self.manifest['checkpoint'].get('path')}), not {checkpoint_sha256[:12]}; "
                "rebuild it with `dawn-data cache-latents`",
            )

    def _map(self, shard: int, name: str) -> np.memmap:
        key = (shard, name)
        m = self._maps.get(key)
        if m is None:
            path = shard_path(self.path, shard)
            header, data_start = read_safetensors_header(path)
            entry = header.get(name)
            if entry is None:
                raise DawnDataError(path, f"shard has no array {name!r}")
            begin, _ = entry["data_offsets"]
            m = np.memmap(
                path,
                dtype=DTYPES[self.dtype][1],
                mode="r",
                offset=data_start + begin,
                shape=tuple(entry["shape"]),
            )
            self._maps[key] = m
        return m

    def read(self, name: str, positions: np.ndarray | list[int]) -> np.ndarray:
        """float32 (len(positions), *shape) of array ``name`` at index rows ``positions``."""
        if name not in self.shapes:
            raise KeyError(f"a {self.level} cache has no {name!r}; it has {sorted(self.shapes)}")
        positions = np.asarray(positions, dtype=np.int64)
        out = np.empty((len(positions), *self.shapes[name]), dtype=np.float32)
        shards, rows = positions // self.shard_size, positions % self.shard_size
        for shard in np.unique(shards):
            sel = np.flatnonzero(shards == shard)
            out[sel] = decode(self._map(int(shard), name)[rows[sel]], self.dtype)
        return out

    def positions_of(self, window_ids: list[str]) -> np.ndarray:
        """Index rows of the given window ids (KeyError naming the first unknown one)."""
        lookup = dict(zip(self.index["window_id"].to_list(), range(self.index.height)))
        try:
            return np.array([lookup[w] for w in window_ids], dtype=np.int64)
        except KeyError as e:
            raise KeyError(f"window {e.args[0]!r} is not in the cache {self.path}") from None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_maps"] = {}
        return state
