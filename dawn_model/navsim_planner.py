"""A trained DAWN checkpoint as the plan function of the NAVSIM agent (`dawn_model.navsim_agent`).

`DawnPlanner(checkpoint)` loads the weights and configuration of a run or checkpoint folder (as
`dawn-model eval` does) and maps what NAVSIM's agent input gives - a front-camera clip, the ego status
in the current frame, the history poses, the driving command - onto the model's inputs: the clip at
the encoder's frame count and size, and the ego-status vector in the layout training used
(`[model.conditioning] ego_features`, then `history_poses` past poses, oldest first). It returns the
top-scoring mode's first 8 poses (4 s at 0.5 s, NAVSIM's trajectory sampling).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dawn_data.errors import DawnDataError
from dawn_model.evaluate import load_dawn
from dawn_model.train.video_data import clip_tensor

NAVSIM_POSES, NAVSIM_DT = 8, 0.5


def status_value(feature: str, status) -> float:
    """One ego feature (a unified frame column name) from a NAVSIM-style EgoStatusInput."""
    values = {
        "ego_vx": lambda: status.velocity[0],
        "ego_vy": lambda: status.velocity[1],
        "ego_ax": lambda: status.acceleration[0],
        "ego_ay": lambda: status.acceleration[1],
        "ego_yaw_rate": lambda: status.yaw_rate,
    }
    if feature not in values:
        raise ValueError(f"NAVSIM's agent input has no ego feature {feature!r} (it has {', '.join(values)})")
    return float(values[feature]())


class DawnPlanner:
    """`planner(clip, status, command) -> (8, 3)` poses (x, y, yaw) in the current rear-axle frame."""

    def __init__(
        self, checkpoint: str | Path, device: str | None = None, rounds: int | None = None, seed: int = 0
    ) -> None:
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model, self.checkpoint = load_dawn(checkpoint, dev)
        cfg = self.model.cfg
        if abs(cfg.trajectory.dt - NAVSIM_DT) > 1e-6 or cfg.trajectory.poses < NAVSIM_POSES:
            raise DawnDataError(
                self.checkpoint,
                f"plans {cfg.trajectory.poses} poses at {cfg.trajectory.dt:g} s; NAVSIM scores "
                f"{NAVSIM_POSES} poses at {NAVSIM_DT:g} s",
            )
        self.num_history = cfg.encoder.frames
        self.image_size = (cfg.encoder.img_width, cfg.encoder.img_height)
        self.options = {} if rounds is None else {"rounds": rounds}
        self.seed = seed

    def status_vector(self, status) -> np.ndarray:
        """(E + 3 P,) float32: the anchor features, then the P poses before the current one (NaN where
        the input has fewer), as `dawn_model.train.windows.window_targets` lays them out."""
        cond = self.model.cfg.conditioning
        feats = [status_value(f, status) for f in cond.ego_features]
        past = np.full((cond.history_poses, 3), np.nan)
        have = np.asarray(status.history, dtype=np.float64)[:-1]
        have = have[len(have) - cond.history_poses :] if cond.history_poses else have[:0]
        if len(have):
            past[cond.history_poses - len(have) :] = have
        return np.concatenate([feats, past.reshape(-1)]).astype(np.float32)

    @torch.no_grad()
    def __call__(self, clip: np.ndarray, status, command: int) -> np.ndarray:
        if clip.shape != (self.num_history, self.image_size[1], self.image_size[0], 3):
            raise ValueError(
                f"clip of shape {clip.shape}; the model takes ({self.num_history}, {self.image_size[1]}, "
                f"{self.image_size[0]}, 3)"
            )
        device = self.model.device
        z = self.model.encode(clip_tensor(torch.from_numpy(np.ascontiguousarray(clip))[None], device))
        ego = torch.from_numpy(self.status_vector(status))[None].to(device)
        c = self.model.conditioning(ego, torch.tensor([int(command)], device=device))
        generator = torch.Generator(device=device).manual_seed(self.seed)
        res = self.model.interact(z, c, generator=generator, **self.options)
        return res.trajectory[0, :NAVSIM_POSES].float().cpu().numpy()
