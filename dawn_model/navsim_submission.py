"""`dawn-model navsim-submission`: the submission file NAVSIM's `run_pdm_score_from_submission` scores.

The format is NAVSIM v1.1's (navtest, the PDM score of NC, DAC, TTC, EP and C that the seed reports
and `dawn_model.eval.pdms` re-implements): a pickled dict

    {"team_name": str, "authors": str, "email": str, "institution": str, "country / region": str,
     "predictions": [{token: navsim.common.dataclasses.Trajectory}]}

with one prediction dict (NAVSIM scores a single seed), keyed by scene token: the OpenScene token of
the scene's current frame (history frame 4 of 4), which the unified dataset keeps as the anchor frame's
`source_token`. NAVSIM's scorer walks its metric cache and looks every cached token up, so the file
holds every anchor of the chosen logs (or the tokens of `--tokens`); tokens NAVSIM does not cache
are ignored by it. NAVSIM v2's two-stage format needs its synthetic scenes, which no unified dataset
holds: create that one with NAVSIM's `run_create_submission_pickle.py` and the shipped agent config.

Each scene goes through `DawnNavsimAgent.compute_trajectory` on an `AgentInput` built, as NAVSIM's own
loader builds it, from the dataset's frames: ego poses relative to the current one, velocity and
acceleration in each frame's ego axes, the one-hot driving command, and the front camera.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from dawn_data.commands import UNKNOWN
from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.targets import poses_in_frame
from dawn_data.windows import windows_for_log

NAVSIM_VERSION = "1.1"
NUM_HISTORY = 4  # NAVSIM's AgentInput: 4 frames, the last is the current one
TEAM_FIELDS = ("team_name", "authors", "email", "institution", "country / region")
CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
FRAME_COLUMNS = [
    "log_id", "frame_index", "timestamp_us", "ego_x", "ego_y", "ego_yaw",
    "ego_vx", "ego_vy", "ego_ax", "ego_ay", "driving_command", "source_token",
]  # fmt: skip


def navsim_dataclasses() -> Any:
    """NAVSIM's `navsim.common.dataclasses` module (ImportError naming what to install without it)."""
    from dawn_model.navsim_agent import NAVSIM_MISSING

    try:
        import navsim.common.dataclasses as dc
    except ImportError as exc:
        raise ImportError(NAVSIM_MISSING) from exc
    return dc


def scene_anchors(
    dataset: Dataset, splits: Sequence[str] | None, tokens: set[str] | None = None
) -> list[tuple[str, int, str]]:
    """(log_id, anchor frame, token) of every frame with NUM_HISTORY consecutive frames up to it."""
    logs = dataset.logs
    if splits is not None:
        logs = logs.filter(pl.col("split").is_in(list(splits)))
    frames = (
        dataset.scan_frames()
        .filter(pl.col("log_id").is_in(logs["log_id"].to_list()))
        .select("log_id", "frame_index", "timestamp_us", "source_token")
        .collect()
        .sort("log_id", "frame_index")
    )
    out = []
    for (log_id,), part in frames.group_by("log_id", maintain_order=True):
        names = part["source_token"].to_list()
        for anchor in windows_for_log(part["timestamp_us"].to_numpy(), dataset.fps, NUM_HISTORY, 0, 1):
            token = names[anchor]
            if token is not None and (tokens is None or token in tokens):
                out.append((log_id, anchor, token))
    return out


def agent_input(dc: Any, frames: pl.DataFrame, anchor: int, images: np.ndarray) -> Any:
    """NAVSIM `AgentInput` of the scene whose current frame is `anchor` (rows of one log, in order);
    `images` (NUM_HISTORY, H, W, 3) are the front-camera frames up to the anchor."""
    rows = frames[anchor - NUM_HISTORY + 1 : anchor + 1]
    pose = rows.select("ego_x", "ego_y", "ego_yaw").to_numpy()
    local = poses_in_frame(pose[:, 0], pose[:, 1], pose[:, 2], *pose[-1])
    dyn = rows.select("ego_vx", "ego_vy", "ego_ax", "ego_ay").cast(pl.Float64).to_numpy()
    if np.isnan(dyn).any():
        raise DawnDataError(
            None,
            f"log {rows['log_id'][0]} frame {anchor}: velocity or acceleration missing (NAVSIM has both)",
        )
    commands = rows["driving_command"].fill_null(UNKNOWN).to_list()
    statuses, cameras, lidars = [], [], []
    for k in range(NUM_HISTORY):
        statuses.append(
            dc.EgoStatus(
                ego_pose=local[k].astype(np.float32),
                ego_velocity=dyn[k, :2].astype(np.float32),
                ego_acceleration=dyn[k, 2:].astype(np.float32),
                driving_command=np.eye(4, dtype=np.int64)[int(commands[k])],
            )
        )
        cams = {name: dc.Camera() for name in CAMERAS}
        cams["cam_f0"] = dc.Camera(image=images[k])
        cameras.append(dc.Cameras(**cams))
        lidars.append(dc.Lidar())
    return dc.AgentInput(ego_statuses=statuses, cameras=cameras, lidars=lidars)


def read_tokens(path: Path) -> set[str]:
    """Tokens, one a line (blank lines and `#` comments ignored)."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as e:
        raise DawnDataError(path, f"cannot read the token list ({e})") from e
    tokens = {line.split("#")[0].strip() for line in lines} - {""}
    if not tokens:
        raise DawnDataError(path, "the token list is empty")
    return tokens


def write_submission(
    agent: Any,
    dataset: Dataset,
    out: Path,
    splits: Sequence[str] | None = ("test",),
    tokens: set[str] | None = None,
    team: dict[str, str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Plan every scene with `agent` (a NAVSIM agent) and pickle the submission to `out` atomically;
    returns the number of predictions."""
    from dawn_data.reader_pool import ReaderPool, read_frames

    dc = navsim_dataclasses()
    anchors = scene_anchors(dataset, splits, tokens)
    if tokens is not None:
        missing = sorted(tokens - {t for _, _, t in anchors})
        if missing:
            raise DawnDataError(
                dataset.root, f"{len(missing)} tokens are not in the dataset's scenes, e.g. {missing[0]}"
            )
    if not anchors:
        raise DawnDataError(dataset.root, f"no scene with {NUM_HISTORY} history frames and a source token")
    agent.initialize()
    cameras = dict(zip(dataset.logs["log_id"].to_list(), dataset.logs["camera"].to_list()))
    frames_by_log: dict[str, pl.DataFrame] = {}
    predictions: dict[str, Any] = {}
    pool = ReaderPool()
    try:
        for done, (log_id, anchor, token) in enumerate(anchors):
            if progress is not None:
                progress(done, len(anchors))
            if log_id not in frames_by_log:
                frames_by_log = {
                    log_id: dataset.frames(log_id=log_id, columns=FRAME_COLUMNS).sort("frame_index")
                }
            video = dataset.root / "videos" / cameras[log_id] / f"{log_id}.mp4"
            images = read_frames(pool, video, anchor - NUM_HISTORY + 1, anchor)
            trajectory = agent.compute_trajectory(agent_input(dc, frames_by_log[log_id], anchor, images))
            if token in predictions:
                raise DawnDataError(dataset.root, f"token {token} names two frames")
            predictions[token] = trajectory
    finally:
        pool.close()
    if progress is not None:
        progress(len(anchors), len(anchors))
    submission = {key: (team or {}).get(key, "") for key in TEAM_FIELDS}
    submission["predictions"] = [predictions]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    with open(tmp, "wb") as f:
        pickle.dump(submission, f)
    os.replace(tmp, out)
    return len(predictions)
