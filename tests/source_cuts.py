"""Cutting a recorded log after a time, in each source's own on-disk format.

Each `cut_*` copies a corpus root to `dst` and removes from one log everything recorded after
`t_us` (the timestamp of a converted frame), as if the recording had stopped right then. The
converter's output for the frames up to that time must not change: that is the causality
property the tests check.
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import av
import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from dawn_data.synth import covla_format


def _load(path: Path):
    return json.loads(path.read_text(encoding="utf-8"))


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj), encoding="utf-8")


def cut_nuscenes(src: Path, dst: Path, scene_name: str, t_us: int, version: str = "v1.0-mini") -> Path:
    """The corpus with scene `scene_name` ending at its last sample at or before `t_us`."""
    shutil.copytree(src, dst, symlinks=True)
    tables = dst / version
    t = {name: _load(tables / f"{name}.json") for name in ("scene", "sample", "sample_data",
         "ego_pose", "sample_annotation", "instance")}  # fmt: skip
    scene = next(s for s in t["scene"] if s["name"] == scene_name)
    of_scene = [s for s in t["sample"] if s["scene_token"] == scene["token"]]
    gone_samples = {s["token"] for s in of_scene if s["timestamp"] > t_us}
    kept = sorted((s for s in of_scene if s["token"] not in gone_samples), key=lambda s: s["timestamp"])
    t["sample"] = [s for s in t["sample"] if s["token"] not in gone_samples]
    for s in t["sample"]:
        if s["next"] in gone_samples:
            s["next"] = ""
    scene["nbr_samples"], scene["last_sample_token"] = len(kept), kept[-1]["token"]
    scene_samples = {s["token"] for s in of_scene}
    gone_sd = {
        sd["token"]
        for sd in t["sample_data"]
        if sd["sample_token"] in gone_samples
        or (sd["sample_token"] in scene_samples and sd["timestamp"] > t_us)
    }
    t["sample_data"] = [sd for sd in t["sample_data"] if sd["token"] not in gone_sd]
    for sd in t["sample_data"]:
        sd["next"] = "" if sd["next"] in gone_sd else sd["next"]
        sd["prev"] = "" if sd["prev"] in gone_sd else sd["prev"]
    used_poses = {sd["ego_pose_token"] for sd in t["sample_data"]}
    t["ego_pose"] = [p for p in t["ego_pose"] if p["token"] in used_poses]
    gone_ann = {a["token"] for a in t["sample_annotation"] if a["sample_token"] in gone_samples}
    t["sample_annotation"] = [a for a in t["sample_annotation"] if a["token"] not in gone_ann]
    by_token = {a["token"]: a for a in t["sample_annotation"]}
    for a in t["sample_annotation"]:
        a["next"] = "" if a["next"] in gone_ann else a["next"]
    instances = []
    for inst in t["instance"]:
        chain, tok = [], inst["first_annotation_token"]
        while tok and tok in by_token:
            chain.append(tok)
            tok = by_token[tok]["next"]
        if chain:
            inst["nbr_annotations"], inst["last_annotation_token"] = len(chain), chain[-1]
            instances.append(inst)
    t["instance"] = instances
    for name, rows in t.items():
        _dump(tables / f"{name}.json", rows)
    can = dst / "can_bus"
    for path in sorted(can.glob(f"{scene_name}_*.json")) if can.is_dir() else []:
        messages = _load(path)
        if (
            isinstance(messages, list)
            and messages
            and isinstance(messages[0], dict)
            and "utime" in messages[0]
        ):
            _dump(path, [m for m in messages if m["utime"] <= t_us])
    return dst


def cut_navsim(src: Path, dst: Path, log: str, t_us: int) -> Path:
    """The corpus with log "SPLIT/NAME" holding only its frames at or before `t_us`."""
    shutil.copytree(src, dst, symlinks=True)
    split, _, name = log.partition("/")
    pkl = dst / "navsim_logs" / split / f"{name}.pkl"
    with open(pkl, "rb") as f:
        frames = pickle.load(f)  # our own test corpus: trusted
    with open(pkl, "wb") as f:
        pickle.dump([fr for fr in frames if fr["timestamp"] <= t_us], f, protocol=pickle.HIGHEST_PROTOCOL)
    return dst


def cut_covla(src: Path, dst: Path, scene: str, last_frame: int) -> Path:
    """The corpus with `scene`'s video, states and captions ending at source frame `last_frame`."""
    shutil.copytree(src, dst, symlinks=True)
    for sub in ("states", "captions"):
        path = dst / sub / f"{scene}.jsonl"
        if path.is_file():
            lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
            path.write_text("\n".join(lines[: last_frame + 1]) + "\n", encoding="utf-8")
    video = dst / "videos" / f"{scene}.mp4"
    with av.open(str(video)) as c:
        frames = []
        for k, vf in enumerate(c.decode(video=0)):
            if k > last_frame:
                break
            frames.append(vf.to_ndarray(format="rgb24"))
    covla_format.write_hevc(video, frames, frames[0].shape[1], frames[0].shape[0])
    return dst


def cut_drivingdojo(src: Path, dst: Path, clip: str, last_frame: int) -> Path:
    """The corpus with `clip` listing its frames up to `last_frame` (and the actions between them)."""
    shutil.copytree(src, dst, symlinks=True)
    meta = _load(dst / "meta.json")
    meta[clip]["videos"] = meta[clip]["videos"][: last_frame + 1]
    meta[clip]["action_info"] = meta[clip]["action_info"][:last_frame]
    _dump(dst / "meta.json", meta)
    return dst


def mcap_stamps(path: Path) -> list[tuple[object, object, object, int]]:
    """(schema, channel, message, capture stamp ns) of every message of a recording, in file order.

    The stamp is the message's own header / Foxglove timestamp (the time it describes); messages
    without one (none here) use the log time.
    """
    from dawn_data.sources.mcap import ChannelDecoder, TransformMessage

    out = []
    decoders = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in decoders:
                decoders[channel.id] = ChannelDecoder(path, channel, schema)
            msg = decoders[channel.id](message.data, message.log_time)
            items = msg if isinstance(msg, list) else [msg]
            stamp = max(int(getattr(m, "stamp_ns", 0)) for m in items)
            if isinstance(msg, TransformMessage) or stamp <= 0:
                stamp = stamp if stamp > 0 else message.log_time
            out.append((schema, channel, message, stamp))
    return out


def cut_mcap(src: Path, dst: Path, log: str, t_us: int) -> Path:
    """The corpus with recording `log` holding only messages stamped at or before `t_us`
    (the frame's capture time, to the microsecond it is stored with)."""
    shutil.copytree(src, dst, symlinks=True)
    path = dst / f"{log}.mcap"
    limit_ns = t_us * 1000 + 999
    kept = [m for m in mcap_stamps(src / f"{log}.mcap") if m[3] <= limit_ns]
    with open(src / f"{log}.mcap", "rb") as f:
        header = make_reader(f).get_header()
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start(profile=header.profile, library=header.library)
        schema_ids, channel_ids = {}, {}
        for schema, channel, message, _ in kept:
            if schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids[schema.id], dict(channel.metadata)
                )
            writer.add_message(
                channel_ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()
    return dst


def frame_values(table) -> list[dict]:
    """Rows of a frames table as dicts (floats compared exactly, NaN equal to NaN)."""
    return table.to_pylist()


def first_difference(full: list[dict], cut: list[dict], columns: list[str]) -> str | None:
    """'column frame k: full value != cut value' for the first disagreement, None when identical."""
    if len(cut) < len(full):
        return f"the cut log has {len(cut)} frames, {len(full)} expected"
    for k, (a, b) in enumerate(zip(full, cut)):
        for col in columns:
            if not _same(a[col], b[col]):
                diff = ""
                if isinstance(a[col], float) and isinstance(b[col], float):
                    diff = f", difference {a[col] - b[col]:.3g}"
                return f"{col} frame {k}: {_short(a[col])} (full log) != {_short(b[col])} (cut log){diff}"
    return None


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (np.isnan(a) and np.isnan(b))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def _short(v) -> str:
    if isinstance(v, list):
        if v and isinstance(v[0], dict):
            return f"[{len(v)} agents, first {_short(v[0])}]"
        return str(v)[:120]
    if isinstance(v, dict):
        return (
            "{"
            + ", ".join(f"{k}={_short(x)}" for k, x in v.items() if k in ("track_id", "x", "vx", "vy"))
            + "}"
        )
    if isinstance(v, float):
        return f"{v:.10g}"
    return repr(v)
