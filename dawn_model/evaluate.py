"""Evaluating a trained DAWN beside the baselines: planning on held-out windows, metrics, reports.

The encoder and resampler run once per window (`encode_windows`); every interaction setting of an
evaluation or ablation then reuses those latents (`plan_windows`), as inference does per sample.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.reader_pool import ReaderPool, read_frames
from dawn_data.targets import window_targets
from dawn_data.windows import GAP_FACTOR, find_windows, windows_for_log
from dawn_model.dawn import DAWN
from dawn_model.eval.baselines import EgoStatusMLP, constant_velocity_scenes, mean_mlp_plan
from dawn_model.eval.nuscenes_metrics import evaluate_nuscenes_modes
from dawn_model.eval.pdms import evaluate_pdms
from dawn_model.eval.scenes import Scene, load_scenes
from dawn_model.serialization import read_config
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.lineage import Parent
from dawn_model.train.video_data import clip_tensor

PROTOCOL_POSES = {"nuscenes": 6, "navsim": 8}  # 3 s and 4 s at 0.5 s
EVAL_SPLITS = ("val", "test")
METHOD_CV, METHOD_MLP = "Constant velocity", "Ego-status MLP"
METHOD_PRIVILEGED = "Privileged MLP"  # the ego-status MLP given the true scenario state (eval/privileged.py)


def load_dawn(checkpoint: str | Path, device: torch.device) -> tuple[DAWN, Path]:
    """A trained DAWN (weights + configuration of a run or checkpoint folder), in eval mode."""
    parent = Parent(checkpoint)
    weights = parent.path / ckpt.MODEL_FILE
    cfg = read_config(weights)
    if cfg is None:
        raise DawnDataError(weights, "weights carry no model configuration")
    model = DAWN(cfg)
    parent.load_into(model)
    return model.to(device).eval(), parent.path


@dataclass
class EvalWindows:
    """Held-out windows with everything planning and scoring need, row-aligned."""

    dataset: Dataset
    windows: pl.DataFrame
    scenes: list[Scene]
    ego_status: np.ndarray  # (N, E)
    command: np.ndarray  # (N,)
    train_scenes: list[Scene] = field(default_factory=list)

    def __len__(self) -> int:
        return self.windows.height


def partial_future_windows(
    dataset: Dataset, windows: pl.DataFrame, history: int, future: int, stride: int
) -> pl.DataFrame:
    """The windows the index leaves out because their log ends (or its frames stop being consecutive)
    fewer than `future` frames after the anchor: the index's columns, last_frame the last frame there is.

    Anchors follow the index's stride and need their whole history, as every window does.
    """
    frames = dataset.scan_frames().select("log_id", "frame_index", "timestamp_us").collect()
    splits = dict(zip(dataset.logs["log_id"].to_list(), dataset.logs["split"].to_list()))
    indexed = set(zip(windows["log_id"].to_list(), windows["anchor_frame"].to_list()))
    rows: dict[str, list] = {c: [] for c in windows.columns}
    for (log_id,), part in frames.sort("log_id", "frame_index").group_by("log_id", maintain_order=True):
        t_us = part["timestamp_us"].to_numpy()
        step_ok = np.diff(t_us.astype(np.int64)) <= GAP_FACTOR * 1e6 / dataset.fps  # frame k -> k + 1
        for anchor in windows_for_log(t_us, dataset.fps, history, 0, stride):
            if (log_id, anchor) in indexed:
                continue
            last = anchor
            while last < min(len(t_us) - 1, anchor + future) and step_ok[last]:
                last += 1
            row = {
                "window_id": f"{log_id}/{anchor:05d}",
                "log_id": log_id,
                "anchor_frame": anchor,
                "first_frame": anchor - history + 1,
                "last_frame": last,
                "split": splits[log_id],
            }
            for c in rows:
                rows[c].append(row[c])
    return pl.DataFrame(rows, schema=windows.schema)


def eval_windows(
    dataset: Dataset,
    model: DAWN,
    splits: Sequence[str] = EVAL_SPLITS,
    limit: int | None = None,
    with_train: bool = True,
    partial_futures: bool = False,
    window_ids: Sequence[str] | None = None,
    family: str | None = None,
) -> EvalWindows:
    """Windows of `splits` (every `len // limit`-th one when limited), their scenes and conditions.

    window_ids: only these windows (LOG_ID/ANCHOR), in this order; family: only the windows whose
    anchor frame's `scenario` is this family. Both are applied before `limit`.

    partial_futures: also the windows whose log ends before their future does (the nuScenes
    protocol decides what to do with them); their scenes have NaN future poses past the log's end
    and boxes for the frames there are.
    """
    cfg = model.cfg
    history, future = cfg.encoder.frames, cfg.predictor.target_frames
    windows, stride = find_windows(dataset, history, future)
    if partial_futures:
        extra = partial_future_windows(dataset, windows, history, future, stride)
        windows = pl.concat([windows, extra]).sort("log_id", "anchor_frame")
    held_out = windows.filter(pl.col("split").is_in(list(splits)))
    if held_out.height == 0:
        raise DawnDataError(
            dataset.root, f"no windows in splits {list(splits)} (has {windows['split'].unique().to_list()})"
        )
    if window_ids is not None:
        held_out = _select_windows(dataset, held_out, list(window_ids), splits)
    if family is not None:
        held_out = _family_windows(dataset, held_out, family)
    if limit is not None and held_out.height > limit:
        picks = np.linspace(0, held_out.height - 1, limit).round().astype(int)
        held_out = held_out[picks.tolist()]
    ids = held_out["window_id"].to_list()
    scenes = load_scenes(
        dataset, window_ids=ids, history=history, future=future, stride=stride, windows=held_out
    )
    by_id = {s.window_id: s for s in scenes}
    scenes = [by_id[i] for i in ids]
    for s in scenes:  # a log ending early: the missing future poses are unknown, not zero
        if len(s.future) < future:
            s.future = np.concatenate([s.future, np.full((future - len(s.future), 3), np.nan)])
    targets = window_targets(
        dataset, held_out, cfg.conditioning.ego_features, cfg.trajectory.poses, cfg.conditioning.history_poses
    )
    train = []
    if with_train:
        train = load_scenes(dataset, split="train", history=history, future=future, stride=stride)
    return EvalWindows(dataset, held_out, scenes, targets.ego_status, targets.command, train)


def _select_windows(
    dataset: Dataset, held_out: pl.DataFrame, window_ids: list[str], splits: Sequence[str]
) -> pl.DataFrame:
    missing = sorted(set(window_ids) - set(held_out["window_id"].to_list()))
    if missing:
        raise DawnDataError(dataset.root / "index", f"no window {missing[0]!r} in splits {list(splits)}")
    order = pl.DataFrame({"window_id": window_ids, "_order": list(range(len(window_ids)))})
    return held_out.join(order, on="window_id").sort("_order").drop("_order")


def _family_windows(dataset: Dataset, held_out: pl.DataFrame, family: str) -> pl.DataFrame:
    frames = dataset.scan_frames()
    if "scenario" not in frames.collect_schema().names():
        raise DawnDataError(dataset.root / "frames", "the frames table has no scenario column")
    anchors = (
        frames.select("log_id", pl.col("frame_index").alias("anchor_frame"), "scenario")
        .filter(pl.col("scenario") == family)
        .collect()
    )
    chosen = held_out.join(anchors, on=["log_id", "anchor_frame"]).drop("scenario")
    if chosen.height == 0:
        raise DawnDataError(dataset.root / "frames", f"no held-out window of scenario family {family!r}")
    return chosen.sort("log_id", "anchor_frame")


@torch.no_grad()
def encode_windows(model: DAWN, data: EvalWindows, batch_size: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """(z (N, Nz, D), c (N, Nc, C)) of every window: encoder, resampler and conditioning run once."""
    device = model.device
    history = model.cfg.encoder.frames
    cams = dict(zip(data.dataset.logs["log_id"].to_list(), data.dataset.logs["camera"].to_list()))
    pool = ReaderPool()
    zs, cs = [], []
    try:
        rows = list(zip(data.windows["log_id"].to_list(), data.windows["anchor_frame"].to_list()))
        for start in range(0, len(rows), batch_size):
            chunk = rows[start : start + batch_size]
            clips = np.stack(
                [
                    read_frames(
                        pool, data.dataset.root / "videos" / cams[log] / f"{log}.mp4", a - history + 1, a
                    )
                    for log, a in chunk
                ]
            )
            zs.append(model.encode(clip_tensor(torch.from_numpy(clips), device)))
            sl = slice(start, start + len(chunk))
            ego = torch.from_numpy(data.ego_status[sl]).to(device)
            cmd = torch.from_numpy(data.command[sl]).to(device)
            cs.append(model.conditioning(ego, cmd))
    finally:
        pool.close()
    return torch.cat(zs), torch.cat(cs)


@dataclass
class Plans:
    trajectory: np.ndarray  # (N, H, 3) top-scoring mode
    modes: np.ndarray  # (N, M, H, 3)
    scores: np.ndarray  # (N, M)
    rounds: list[np.ndarray]  # per hypothesis a_0..a_K: (N, H, 3) top mode by final scores


@torch.no_grad()
def plan_windows(
    model: DAWN, z: torch.Tensor, c: torch.Tensor, batch_size: int = 32, seed: int = 0, **options: Any
) -> Plans:
    """Run the interaction loop on encoded windows with the given switches (rounds, horizon_s, ...)."""
    gen = torch.Generator(device=model.device).manual_seed(seed)
    out: dict[str, list] = {"trajectory": [], "modes": [], "scores": [], "rounds": []}
    for start in range(0, len(z), batch_size):
        res = model.interact(
            z[start : start + batch_size], c[start : start + batch_size], generator=gen, **options
        )
        best = res.scores.argmax(dim=-1)
        idx = torch.arange(len(best), device=best.device)
        out["trajectory"].append(res.trajectory.cpu().numpy())
        out["modes"].append(res.modes.cpu().numpy())
        out["scores"].append(res.scores.cpu().numpy())
        out["rounds"].append([h[idx, best].cpu().numpy() for h in res.hypotheses])
    per_round = [np.concatenate([r[k] for r in out["rounds"]]) for k in range(len(out["rounds"][0]))]
    return Plans(
        np.concatenate(out["trajectory"]),
        np.concatenate(out["modes"]),
        np.concatenate(out["scores"]),
        per_round,
    )


@torch.no_grad()
def plan_latency_ms(model: DAWN, data: EvalWindows, repeats: int = 5, **options: Any) -> float:
    """Median wall time of planning one window from its clip (encoder included), batch 1."""
    single = EvalWindows(
        data.dataset, data.windows[:1], data.scenes[:1], data.ego_status[:1], data.command[:1]
    )
    times = []
    for r in range(repeats + 1):
        t0 = time.perf_counter()
        z, c = encode_windows(model, single, batch_size=1)
        plan_windows(model, z, c, batch_size=1, seed=r, **options)
        if r:  # the first run warms up
            times.append((time.perf_counter() - t0) * 1000)
    return float(np.median(times))


def score(
    protocol: str,
    plans: dict[str, np.ndarray],
    scenes: list[Scene],
    collision: Sequence[str] = ("geometric",),
    partial_futures: str = "drop",
) -> dict[str, dict[str, float]]:
    """Metrics of each method's (N, H, 3) plans under a protocol.

    nuScenes: `collision` modes side by side (the first under the plain column names) and the
    `partial_futures` convention (see eval/nuscenes_metrics.py).
    """
    if protocol == "nuscenes":
        n = PROTOCOL_POSES["nuscenes"]
        return {
            name: evaluate_nuscenes_modes(p[:, :n], scenes, collision, partial_futures)
            for name, p in plans.items()
        }
    if protocol == "navsim":
        if any(np.isnan(s.future).any() for s in scenes):
            raise ValueError("PDMS needs windows with their whole future; load them without partial futures")
        return evaluate_pdms({name: p[:, : PROTOCOL_POSES["navsim"]] for name, p in plans.items()}, scenes)
    raise ValueError(f"unknown protocol {protocol!r}; use nuscenes or navsim")


# seeds of each MLP baseline, their plans averaged: on a small corpus one seed against another moves
# a family's L2@3s by tenths of a metre, as much as the effects the controls are read against
MLP_SEEDS = 3


def baselines(
    data: EvalWindows, protocol: str, epochs: int = 300, seed: int = 0, mlp_seeds: int = MLP_SEEDS
) -> dict[str, np.ndarray]:
    """Constant velocity and the ego-status MLP (trained on the dataset's train windows); with
    scenario families in the windows (a scenario corpus) the privileged MLP as well. Each MLP is
    trained with seeds seed .. seed + mlp_seeds - 1 and its plan is the mean of theirs."""
    if not data.train_scenes:
        raise DawnDataError(data.dataset.root, "no train windows to fit the ego-status MLP on")
    if mlp_seeds < 1:
        raise ValueError(f"mlp_seeds = {mlp_seeds} must be >= 1")
    seeds, poses = range(seed, seed + mlp_seeds), PROTOCOL_POSES["navsim"]
    mlps: dict[str, type[EgoStatusMLP]] = {METHOD_MLP: EgoStatusMLP}
    if any(s.family is not None for s in data.scenes):
        from dawn_model.eval.privileged import PrivilegedMLP

        mlps[METHOD_PRIVILEGED] = PrivilegedMLP
    out = {METHOD_CV: constant_velocity_scenes(data.scenes, poses)}
    for name, cls in mlps.items():
        out[name] = mean_mlp_plan(cls, data.train_scenes, data.scenes, poses, epochs, seeds)
    return out
