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
        """(E + 3 P,) float32: the ego status in the layout training used, through the shared code path
        (`EgoStatusInput.vector`, i.e. `dawn_data.ego_status.status_vector`)."""
        cond = self.model.cfg.conditioning
        return status.vector(cond.ego_features, cond.history_poses)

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
