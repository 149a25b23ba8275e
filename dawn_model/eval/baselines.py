"""Baselines evaluated beside the model: constant velocity and an ego-status MLP.

Ego status alone is known to score well on open-loop nuScenes planning, so every results table
carries these two rows:

* `constant_velocity`: keeps the anchor's speed, direction of motion relative to the heading, and
  yaw rate: a circular arc (a straight line when the yaw rate is 0).
* `EgoStatusMLP`: a 3-hidden-layer MLP (as NAVSIM's EgoStatusMLP agent, with the history poses
  added) from velocity, acceleration, yaw rate, the one-hot driving command and the history
  poses to the future poses; inputs and targets are standardised with training statistics,
  trained with Adam on an L1 loss.

Both read the ego status of the evaluation scenes, which is the converter's (measured at the
anchor or derived from earlier samples only, `dawn_data.ego_status`): the same inputs the model
gets. A value the source lacks (NaN) is zero for the baselines.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dawn_data.staging import atomic_path
from dawn_model.eval.scenes import Scene, SceneBatch, stack_scenes

NUM_COMMANDS = 4
COMMAND_SLICE = slice(5, 5 + NUM_COMMANDS)  # columns of the one-hot command in ego_status_features


def constant_velocity(
    velocity: np.ndarray, yaw_rate: np.ndarray, num_poses: int, dt: float = 0.5
) -> np.ndarray:
    """(B, 2) ego-frame velocity and (B,) yaw rate -> (B, num_poses, 3) poses at dt.

    The velocity direction turns with the yaw rate: with beta = atan2(vy, vx) and speed v,
    position(t) = integral of v (cos(beta + w s), sin(beta + w s)) ds, computed in the closed form
    v t sinc(w t / 2) (cos, sin)(beta + w t / 2), exact for any w including 0.
    """
    velocity = np.asarray(velocity, dtype=np.float64)
    w = np.asarray(yaw_rate, dtype=np.float64)[:, None]  # (B, 1)
    t = dt * np.arange(1, num_poses + 1)[None, :]  # (1, P)
    speed = np.hypot(velocity[:, 0], velocity[:, 1])[:, None]
    beta = np.arctan2(velocity[:, 1], velocity[:, 0])[:, None]
    chord = speed * t * np.sinc(w * t / (2 * np.pi))  # np.sinc(x) = sin(pi x) / (pi x)
    mid = beta + w * t / 2
    return np.stack([chord * np.cos(mid), chord * np.sin(mid), np.broadcast_to(w * t, chord.shape)], axis=-1)


def constant_velocity_scenes(scenes: Sequence[Scene] | SceneBatch, num_poses: int) -> np.ndarray:
    batch = scenes if isinstance(scenes, SceneBatch) else stack_scenes(scenes)
    return constant_velocity(np.nan_to_num(batch.velocity), np.nan_to_num(batch.yaw_rate), num_poses)


def ego_status_features(batch: SceneBatch) -> np.ndarray:
    """(B, 9 + 3 (H - 1)) inputs: vx, vy, ax, ay, yaw rate, one-hot command, history poses but the anchor."""
    command = np.zeros((len(batch), NUM_COMMANDS))
    command[np.arange(len(batch)), np.clip(batch.command, 0, NUM_COMMANDS - 1)] = 1.0
    history = batch.history[:, :-1].reshape(len(batch), -1)  # the anchor pose is always (0, 0, 0)
    status = np.concatenate([batch.velocity, batch.acceleration, batch.yaw_rate[:, None]], axis=1)
    return np.concatenate([np.nan_to_num(status), command, history], axis=1).astype(np.float32)


class _MLP(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, out_dim),
        )
        # standardisation statistics, saved with the weights
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))
        self.register_buffer("out_mean", torch.zeros(out_dim))
        self.register_buffer("out_std", torch.ones(out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, in_dim) raw -> (B, out_dim) normalised
        return self.net((x - self.in_mean) / self.in_std)


class EgoStatusMLP:
    """Ego-status MLP planner: `fit` on training scenes, `predict` poses, `save` / `load`."""

    extra_inputs = 0  # inputs a subclass's `_inputs` appends after the ego-status features

    def __init__(self, num_poses: int, history: int = 4, hidden: int = 256, seed: int = 0) -> None:
        self.num_poses, self.history, self.hidden, self.seed = num_poses, history, hidden, seed
        torch.manual_seed(seed)
        self.model = _MLP(9 + 3 * (history - 1) + self.extra_inputs, 3 * num_poses, hidden)

    def _inputs(self, scenes: Sequence[Scene] | SceneBatch) -> tuple[SceneBatch, torch.Tensor]:
        batch = scenes if isinstance(scenes, SceneBatch) else stack_scenes(scenes)
        if batch.history.shape[1] != self.history:
            raise ValueError(f"model expects {self.history} history frames, got {batch.history.shape[1]}")
        return batch, torch.from_numpy(ego_status_features(batch))

    def fit(
        self,
        scenes: Sequence[Scene] | SceneBatch,
        epochs: int = 300,
        lr: float = 1e-3,
        batch_size: int = 256,
        weight_decay: float = 0.0,
        threads: int | None = 1,
    ) -> list[float]:
        """Train on the scenes' recorded futures; returns the mean training loss of every epoch.

        `threads`: torch threads while training (restored afterwards); the network is so small that
        intra-op parallelism only adds synchronisation (one thread is ~15x faster on 2 busy cores).
        """
        previous = torch.get_num_threads()
        if threads is not None:
            torch.set_num_threads(threads)
        try:
            return self._fit(scenes, epochs, lr, batch_size, weight_decay)
        finally:
            torch.set_num_threads(previous)

    def _input_statistics(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) that standardise the inputs, from the training inputs x (N, in_dim)."""
        mean, std = x.mean(0), x.std(0, unbiased=False).clamp_min(1e-2)
        # the one-hot command stays as it is: a command absent from training (std 0) must not explode
        mean[COMMAND_SLICE], std[COMMAND_SLICE] = 0.0, 1.0
        return mean, std

    def _fit(
        self,
        scenes: Sequence[Scene] | SceneBatch,
        epochs: int,
        lr: float,
        batch_size: int,
        weight_decay: float,
    ) -> list[float]:
        batch, x = self._inputs(scenes)
        if batch.future.shape[1] < self.num_poses:
            raise ValueError(f"scenes have {batch.future.shape[1]} future frames, {self.num_poses} needed")
        y = torch.from_numpy(batch.future[:, : self.num_poses].reshape(len(batch), -1).astype(np.float32))
        m = self.model
        mean, std = self._input_statistics(x)
        m.in_mean.copy_(mean)
        m.in_std.copy_(std)
        m.out_mean.copy_(y.mean(0))
        m.out_std.copy_(y.std(0, unbiased=False).clamp_min(1e-3))
        target = (y - m.out_mean) / m.out_std
        opt = torch.optim.Adam(m.net.parameters(), lr=lr, weight_decay=weight_decay)
        gen = torch.Generator().manual_seed(self.seed)
        losses = []
        m.train()
        for _ in range(epochs):
            order = torch.randperm(len(x), generator=gen)
            total = 0.0
            for start in range(0, len(x), batch_size):
                idx = order[start : start + batch_size]
                loss = nn.functional.l1_loss(m(x[idx]), target[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
            losses.append(total / len(x))
        m.eval()
        return losses

    @torch.no_grad()
    def predict(self, scenes: Sequence[Scene] | SceneBatch) -> np.ndarray:
        """(B, num_poses, 3) planned poses."""
        _, x = self._inputs(scenes)
        m = self.model.eval()
        out = m(x) * m.out_std + m.out_mean
        return out.reshape(len(x), self.num_poses, 3).double().numpy()

    def save(self, path: str | Path) -> None:
        """Weights and statistics as safetensors, the constructor arguments in its metadata."""
        from safetensors.torch import save_file

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "num_poses": self.num_poses,
            "history": self.history,
            "hidden": self.hidden,
            "seed": self.seed,
        }
        state = {k: v.contiguous() for k, v in self.model.state_dict().items()}
        with atomic_path(path) as tmp:
            save_file(state, str(tmp), metadata={"ego_status_mlp": json.dumps(meta)})

    @classmethod
    def load(cls, path: str | Path) -> EgoStatusMLP:
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {})["ego_status_mlp"])
        model = cls(meta["num_poses"], meta["history"], meta["hidden"], meta["seed"])
        model.model.load_state_dict(load_file(str(path)))
        model.model.eval()
        return model


def mean_mlp_plan(
    cls: type[EgoStatusMLP],
    train: Sequence[Scene],
    evaluate: Sequence[Scene],
    num_poses: int,
    epochs: int = 300,
    seeds: Sequence[int] = (0,),
) -> np.ndarray:
    """(B, num_poses, 3) the mean plan for `evaluate` of `cls` trained on `train` once per seed."""
    plans = []
    for seed in seeds:
        mlp = cls(num_poses, history=len(train[0].history), seed=seed)
        mlp.fit(train, epochs=epochs)
        plans.append(mlp.predict(evaluate))
    return np.mean(plans, axis=0)


def baseline_predictions(
    train: Sequence[Scene], evaluate: Sequence[Scene], num_poses: int, epochs: int = 300, seed: int = 0
) -> dict[str, np.ndarray]:
    """Both baselines' plans for `evaluate`, the MLP trained on `train`: name -> (B, num_poses, 3)."""
    return {
        "constant velocity": constant_velocity_scenes(evaluate, num_poses),
        "ego-status MLP": mean_mlp_plan(EgoStatusMLP, train, evaluate, num_poses, epochs, (seed,)),
    }
