"""Compare `dawn-data export lerobot` outputs, loaded by the real `lerobot`, with their unified datasets.

Runs inside the environment scripts/check_lerobot.sh builds (lerobot, torch, datasets, pyarrow, av):
it reads the unified dataset with pyarrow and PyAV only, never with this toolkit, so the two sides
share no code. Usage: python check_lerobot.py UNIFIED EXPORT [UNIFIED EXPORT ...]
Exit status 1 when anything differs.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path

import av
import datasets
import numpy as np
import pyarrow.parquet as pq
import torch
from lerobot import __version__ as lerobot_version
from lerobot.datasets.lerobot_dataset import LeRobotDataset

COMMANDS = {0: "turn left", 1: "go straight", 2: "turn right", 3: "follow the lane"}
ROW = "{:<12} {:<10} {:>8} {:>6} {:>8} {:>10} {:>5}  {}"
POSE_ATOL = 2e-3  # m; LeRobot returns float32 positions relative to the episode's origin
failures: list[str] = []


def check(ok: bool, what: str) -> bool:
    if not ok:
        failures.append(what)
    return ok


def read_unified(root: Path) -> tuple[dict, dict[str, dict], dict[str, list[dict]]]:
    info = json.loads((root / "meta" / "info.json").read_text())
    logs = {r["log_id"]: r for r in pq.read_table(root / "meta" / "logs.parquet").to_pylist()}
    frames: dict[str, list[dict]] = {}
    for name in info["frames_files"]:
        for row in pq.read_table(root / name).to_pylist():
            frames.setdefault(row["log_id"], []).append(row)
    return info, logs, frames


def decode_all(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def expected_action(rows: list[dict], k: int) -> list[float]:
    if k + 1 >= len(rows):
        return [math.nan] * 3
    a, b = rows[k], rows[k + 1]
    dx, dy = b["ego_x"] - a["ego_x"], b["ego_y"] - a["ego_y"]
    c, s = math.cos(a["ego_yaw"]), math.sin(a["ego_yaw"])
    return [c * dx + s * dy, -s * dx + c * dy, wrap(b["ego_yaw"] - a["ego_yaw"])]


def close(got, want, atol: float) -> bool:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return bool(np.all((np.isnan(got) & np.isnan(want)) | (np.abs(got - want) <= atol)))


def compare(unified: Path, export: Path, backend: str) -> dict:
    info, logs, frames = read_unified(unified)
    ds = LeRobotDataset(f"local/{export.name}", root=export, video_backend=backend)
    key = ds.meta.video_keys[0]
    episodes = ds.meta.episodes
    fps = ds.meta.fps
    stats = {"frames": 0, "video_equal": 0, "pose_err": 0.0, "tasks": set()}
    check(
        ds.num_episodes == info["num_logs"], f"{export}: {ds.num_episodes} episodes, {info['num_logs']} logs"
    )
    check(len(ds) == info["num_frames"], f"{export}: {len(ds)} frames, the dataset has {info['num_frames']}")
    videos = {}
    for e in range(ds.num_episodes):
        lid = episodes[e]["log_id"]
        rows = frames[lid]
        videos[lid] = decode_all(unified / "videos" / logs[lid]["camera"] / f"{lid}.mp4")
        origin = np.array(
            [episodes[e]["ego_origin_x"], episodes[e]["ego_origin_y"], episodes[e]["ego_origin_z"]]
        )
        check(episodes[e]["split"] == logs[lid]["split"], f"{export}: episode {e} split")
        check(episodes[e]["length"] == len(rows), f"{export}: episode {e} length")
        start = episodes[e]["dataset_from_index"]
        for k, row in enumerate(rows):
            item = ds[start + k]
            where = f"{export.name} ({backend}) episode {e} ({lid}) frame {k}"
            check(int(item["episode_index"]) == e and int(item["frame_index"]) == k, f"{where}: indices")
            check(float(item["timestamp"]) == k / fps, f"{where}: timestamp {float(item['timestamp'])}")
            check(int(item["observation.timestamp_us"]) == row["timestamp_us"], f"{where}: timestamp_us")
            pose = item["observation.ego_pose"].double().numpy()
            want = np.array([row["ego_x"], row["ego_y"], row["ego_z"]])
            err = float(np.abs(pose[:3] + origin - want).max())
            stats["pose_err"] = max(stats["pose_err"], err)
            check(err <= POSE_ATOL and abs(wrap(pose[3] - row["ego_yaw"])) < 1e-5, f"{where}: pose {pose}")
            state = [
                row[c] if row[c] is not None else math.nan
                for c in ("ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_yaw_rate")
            ]
            check(close(item["observation.state"], state, 1e-4), f"{where}: state")
            cmd = 3 if row["driving_command"] is None else row["driving_command"]
            check(int(item["observation.driving_command"]) == cmd, f"{where}: command")
            check(close(item["action"], expected_action(rows, k), 1e-4), f"{where}: action {item['action']}")
            caption = (row["caption"] or "").strip()
            task = caption or COMMANDS[cmd]
            check(item["task"] == task, f"{where}: task {item['task']!r} != {task!r}")
            stats["tasks"].add(item["task"])
            image = (item[key] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
            equal = np.array_equal(image, videos[lid][k])
            check(
                equal,
                f"{where}: video frame differs (max {np.abs(image.astype(int) - videos[lid][k]).max()})",
            )
            stats["video_equal"] += equal
            stats["frames"] += 1

    # History and future through delta_timestamps, as a policy would ask for them.
    window = LeRobotDataset(
        f"local/{export.name}",
        root=export,
        video_backend=backend,
        delta_timestamps={key: [-1 / fps, 0.0], "action": [0.0, 1 / fps, 2 / fps]},
    )
    lid = episodes[0]["log_id"]
    item = window[1]
    check(torch.equal(item[f"{key}_is_pad"], torch.tensor([False, False])), f"{export}: video window pad")
    past = (item[key][0] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    check(np.array_equal(past, videos[lid][0]), f"{export}: delta_timestamps past frame differs")
    check(
        tuple(item["action"].shape) == (3, 3), f"{export}: action window shape {tuple(item['action'].shape)}"
    )
    last = window[episodes[0]["length"] - 1]
    check(last["action_is_pad"].tolist() == [False, True, True], f"{export}: action pad at the episode end")
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    check(tuple(batch[key].shape[:2]) == (4, 3), f"{export}: DataLoader batch")
    return stats


def writer_reference(export: Path) -> list[str]:
    """Differences between the export's files and what LeRobot's own writer records for its features."""
    info = json.loads((export / "meta" / "info.json").read_text())
    features = {
        k: dict(v)
        for k, v in info["features"].items()
        if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    for f in features.values():
        f.pop("info", None)
        f["shape"] = tuple(f["shape"])
    problems = []
    with tempfile.TemporaryDirectory() as tmp:
        ref = LeRobotDataset.create(
            "local/reference",
            fps=info["fps"],
            features=features,
            root=Path(tmp) / "ref",
            robot_type=info["robot_type"],
        )
        for _ in range(2):
            for _ in range(3):
                frame = {"task": "go straight"}
                for k, f in features.items():
                    if f["dtype"] == "video":
                        frame[k] = np.zeros(f["shape"], np.uint8)
                    else:
                        frame[k] = np.zeros(f["shape"], f["dtype"])
                ref.add_frame(frame)
            ref.save_episode()
        ref.finalize()
        root = Path(tmp) / "ref"
        ref_info = json.loads((root / "meta" / "info.json").read_text())
        if set(ref_info) != set(info):
            extra, lacking = sorted(set(info) - set(ref_info)), sorted(set(ref_info) - set(info))
            problems.append(f"info.json keys: export has {extra} more, lacks {lacking}")
        for k, f in ref_info["features"].items():
            mine = info["features"].get(k, {})
            if (f["dtype"], f["shape"], f["names"]) != (
                mine.get("dtype"),
                mine.get("shape"),
                mine.get("names"),
            ):
                problems.append(f"feature {k}: LeRobot {f} export {mine}")
        ref_data = pq.read_schema(next(root.glob("data/*/*.parquet")))
        my_data = pq.read_schema(next(export.glob("data/*/*.parquet")))
        if [(f.name, f.type) for f in ref_data] != [(f.name, f.type) for f in my_data]:
            theirs, mine = (s.to_string(show_schema_metadata=False) for s in (ref_data, my_data))
            problems.append(f"data schema: LeRobot {theirs} export {mine}")
        if (
            json.loads(ref_data.metadata[b"huggingface"])["info"]
            != json.loads(my_data.metadata[b"huggingface"])["info"]
        ):
            problems.append("data file 'huggingface' metadata differs")
        ref_ep = pq.read_schema(next(root.glob("meta/episodes/*/*.parquet")))
        my_ep = pq.read_schema(next(export.glob("meta/episodes/*/*.parquet")))
        for f in ref_ep:
            if f.name not in my_ep.names:
                problems.append(f"episodes column {f.name} missing")
            elif my_ep.field(f.name).type != f.type:
                problems.append(
                    f"episodes column {f.name}: LeRobot {f.type} export {my_ep.field(f.name).type}"
                )
        import pandas as pd

        ref_tasks, my_tasks = (
            pd.read_parquet(root / "meta" / "tasks.parquet"),
            pd.read_parquet(export / "meta" / "tasks.parquet"),
        )
        if list(ref_tasks.columns) != list(my_tasks.columns) or ref_tasks.index.name != my_tasks.index.name:
            theirs = (list(ref_tasks.columns), ref_tasks.index.name)
            problems.append(
                f"tasks.parquet: LeRobot {theirs} export {(list(my_tasks.columns), my_tasks.index.name)}"
            )
        ref_stats = json.loads((root / "meta" / "stats.json").read_text())
        my_stats = json.loads((export / "meta" / "stats.json").read_text())
        for k, s in ref_stats.items():
            if set(s) != set(my_stats.get(k, {})):
                problems.append(f"stats.json {k}: LeRobot {sorted(s)} export {sorted(my_stats.get(k, {}))}")
            elif any(np.shape(v) != np.shape(my_stats[k][n]) for n, v in s.items()):
                problems.append(f"stats.json {k}: shapes differ")
    return problems


def card_configs(unified: Path, export: Path) -> str:
    out = []
    for name in ("frames", "logs", "windows"):
        d = datasets.load_dataset(str(unified), name, split="full")
        table = {"frames": "data", "logs": "meta/logs.parquet", "windows": "index"}[name]
        rows = sum(
            pq.read_metadata(p).num_rows
            for p in sorted(
                unified.glob(f"{table}/*.parquet") if table != "meta/logs.parquet" else [unified / table]
            )
        )
        check(d.num_rows == rows, f"{unified}: datasets config {name} has {d.num_rows} rows, files {rows}")
        out.append(f"{name} {d.num_rows}")
    exported = datasets.load_dataset(str(export), split="train")
    info = json.loads((export / "meta" / "info.json").read_text())
    check(exported.num_rows == info["total_frames"], f"{export}: datasets reads {exported.num_rows} rows")
    out.append(f"export {exported.num_rows}")
    return ", ".join(out)


def backends() -> list[str]:
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401

        return ["pyav", "torchcodec"]
    except Exception as e:  # noqa: BLE001 - torchcodec needs the system's FFmpeg libraries
        print(f"torchcodec unavailable ({type(e).__name__}); checking the pyav backend only")
        return ["pyav"]


def main(args: list[str]) -> int:
    pairs = [(Path(a), Path(b)) for a, b in zip(args[::2], args[1::2])]
    print(f"lerobot {lerobot_version}, torch {torch.__version__}, datasets {datasets.__version__}")
    print(
        ROW.format(
            "export", "backend", "episodes", "frames", "video ==", "pose err m", "tasks", "datasets rows"
        )
    )
    for unified, export in pairs:
        t0 = time.time()
        configs = card_configs(unified, export)
        for backend in backends():
            s = compare(unified, export, backend)
            n_ep = json.loads((export / "meta" / "info.json").read_text())["total_episodes"]
            err = f"{s['pose_err']:.1e}"
            print(
                ROW.format(
                    export.name, backend, n_ep, s["frames"], s["video_equal"], err, len(s["tasks"]), configs
                )
            )
        for p in writer_reference(export):
            check(False, f"{export}: {p}")
        print(f"{'':<14} writer-reference schema check done ({time.time() - t0:.1f} s)")
    if failures:
        print(f"\n{len(failures)} differences:")
        for f in failures[:40]:
            print("  " + f)
        return 1
    print("\nall frames, poses, actions, tasks and video frames match")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
