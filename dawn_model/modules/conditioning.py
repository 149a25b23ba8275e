"""Non-visual conditions: ego-status and driving-command tokens c, and the diffusion timestep embedding."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dawn_model.config import ConditioningConfig
from dawn_model.modules.layers import MLP

NUM_CONDITION_TOKENS = 2  # [ego status, driving command]


class ConditionEncoder(nn.Module):
    """c = C(l): ego status (B, E) and driving command (B,) -> condition tokens (B, 2, dim).

    The ego status is ``cfg.ego_features`` followed by ``cfg.history_poses`` past poses (``num_inputs``
    values). Entries may be NaN where a source lacks them (nullable columns): such entries are zeroed
    and flagged, so the MLP sees (value / scale, missing) pairs and "unknown" is distinct from "zero".
    """

    def __init__(self, cfg: ConditioningConfig, dim: int) -> None:
        super().__init__()
        self.num_features = cfg.num_inputs
        self.register_buffer(
            "ego_scale", torch.tensor(cfg.input_scale, dtype=torch.float32), persistent=False
        )
        self.ego = MLP(2 * self.num_features, dim, dim)
        self.command = nn.Embedding(cfg.commands, dim)
        self.kind = nn.Parameter(torch.zeros(NUM_CONDITION_TOKENS, dim))
        nn.init.normal_(self.command.weight, std=0.02)
        nn.init.normal_(self.kind, std=0.02)

    def forward(self, ego_status: Tensor, command: Tensor) -> Tensor:
        if ego_status.ndim != 2 or ego_status.shape[1] != self.num_features:
            raise ValueError(f"ego_status must be (B, {self.num_features}), got {tuple(ego_status.shape)}")
        ego_status = ego_status.to(self.ego_scale.dtype)
        missing = torch.isnan(ego_status)
        values = torch.where(missing, torch.zeros_like(ego_status), ego_status / self.ego_scale)
        ego = self.ego(torch.cat((values, missing.to(values.dtype)), dim=-1))  # (B, dim)
        cmd = self.command(command.long())  # (B, dim)
        return torch.stack((ego, cmd), dim=1) + self.kind  # (B, 2, dim)


class TimestepEmbedder(nn.Module):
    """Diffusion timestep (B,) -> (B, dim): sinusoidal features followed by an MLP, as in DiT."""

    def __init__(self, dim: int, frequency_dim: int = 256, max_period: float = 10000.0) -> None:
        super().__init__()
        self.frequency_dim = frequency_dim
        self.max_period = max_period
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def features(self, t: Tensor) -> Tensor:
        half = self.frequency_dim // 2
        freqs = torch.exp(-math.log(self.max_period) * torch.arange(half, device=t.device) / half)
        args = t.float().unsqueeze(-1) * freqs  # (B, half)
        return torch.cat((torch.cos(args), torch.sin(args)), dim=-1)

    def forward(self, t: Tensor) -> Tensor:
        return self.mlp(self.features(t).to(self.mlp[0].weight.dtype))
