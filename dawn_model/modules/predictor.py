"""World Predictor P(z, c, a): a causal Transformer that rolls the latent world forward in time.

The sequence is a series of time blocks, one per 1/fps step. Block 0 holds the condition tokens c, the
context latents z (= z_0) and, when an action hypothesis is given, the token of pose 1; block s >= 1 holds
the latent state z_s and the token of pose s+1. The outputs at the latent positions of block s predict
z_{s+1}. Attention is block-causal (a token sees its own block and earlier ones) and RoPE rotates queries
and keys by the block's time index, so a later input can never change an earlier output.

Two ways to run it: ``forward`` is teacher-forced (inputs are the target latents, one pass, used to train
on the latent cache) and ``rollout`` is autoregressive (each prediction is fed back; keys and values of
earlier blocks are cached, which is exact because of the block-causal mask).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from dawn_model.config import PredictorConfig
from dawn_model.modules.layers import MLP
from dawn_model.modules.rope import apply_rope, rope_1d

KV = tuple[Tensor, Tensor]


class CausalSelfAttention(nn.Module):
    """Self-attention with 1D RoPE over time and an optional key / value cache of earlier blocks."""

    def __init__(self, dim: int, heads: int, qkv_bias: bool) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self, x: Tensor, rope: tuple[Tensor, Tensor], mask: Tensor | None, past: KV | None
    ) -> tuple[Tensor, KV]:
        b, n, c = x.shape
        qkv = self.qkv(x).unflatten(-1, (3, self.heads, -1)).permute(2, 0, 3, 1, 4)  # (3, B, h, n, hd)
        cos, sin = rope  # (n, hd), or (1, hd) when every token of x is at the same time
        q, k = apply_rope(qkv[:2], cos, sin)  # queries and keys in one rotation
        v = qkv[2]
        if past is not None:
            k, v = torch.cat((past[0], k), dim=2), torch.cat((past[1], v), dim=2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(b, n, c)), (k, v)


class PredictorBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, qkv_bias: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = CausalSelfAttention(dim, heads, qkv_bias)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(
        self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor | None, past: KV | None
    ) -> tuple[Tensor, KV]:
        h, kv = self.attn(self.norm1(x), (cos, sin), mask, past)
        x = x + h
        return x + self.mlp(self.norm2(x)), kv


class WorldPredictor(nn.Module):
    """z (B, Nz, latent_dim), c (B, Nc, cond_dim), a (B, H, 3) -> future latents (B, F, Nz, latent_dim)."""

    KIND_CONDITION, KIND_LATENT, KIND_ACTION = 0, 1, 2

    def __init__(
        self, cfg: PredictorConfig, latent_dim: int, cond_dim: int, num_latents: int, poses: int
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_latents = num_latents
        self.poses = poses
        d = cfg.dim
        self.latent_in = nn.Linear(latent_dim, d)
        self.cond_in = nn.Linear(cond_dim, d)
        self.action_in = nn.Linear(3, d)
        self.slot = nn.Parameter(torch.zeros(1, num_latents, d))  # identity of each latent token
        self.kind = nn.Parameter(torch.zeros(3, d))  # condition / latent / action token
        self.blocks = nn.ModuleList(
            [PredictorBlock(d, cfg.heads, cfg.mlp_ratio, cfg.qkv_bias) for _ in range(cfg.depth)]
        )
        self.norm = nn.LayerNorm(d)
        self.latent_out = nn.Linear(d, latent_dim)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.trunc_normal_(self.slot, std=0.02)
        nn.init.trunc_normal_(self.kind, std=0.02)
        for i, block in enumerate(self.blocks, start=1):  # depth-scaled residual branches
            block.attn.proj.weight.data.div_((2.0 * i) ** 0.5)
            block.mlp.fc2.weight.data.div_((2.0 * i) ** 0.5)

    def _block(self, step: int, z_t: Tensor, c: Tensor | None, action: Tensor | None) -> tuple[Tensor, int]:
        """Tokens of time block `step` (B, n, dim) and the index of its first latent token."""
        parts = []
        if step == 0 and c is not None:
            parts.append(self.cond_in(c) + self.kind[self.KIND_CONDITION])
        start = sum(p.shape[1] for p in parts)
        parts.append(self.latent_in(z_t) + self.slot + self.kind[self.KIND_LATENT])
        if action is not None and step < action.shape[1]:
            pose = action[:, step : step + 1]  # pose step+1 drives the transition z_step -> z_step+1
            parts.append(self.action_in(pose.to(z_t.dtype)) + self.kind[self.KIND_ACTION])
        return torch.cat(parts, dim=1), start

    def _check(self, z: Tensor, action: Tensor | None) -> None:
        if z.ndim != 3 or z.shape[1] != self.num_latents:
            raise ValueError(f"predictor expects z (B, {self.num_latents}, D), got {tuple(z.shape)}")
        if action is not None and (action.ndim != 3 or action.shape[0] != z.shape[0] or action.shape[2] != 3):
            raise ValueError(f"action must be (B, H, 3), got {tuple(action.shape)}")

    def _rope(self, times: Tensor) -> tuple[Tensor, Tensor]:
        return rope_1d(times, self.cfg.dim // self.cfg.heads, self.cfg.rope_base)

    def _run_block(
        self, block: PredictorBlock, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor | None, past: KV | None
    ) -> tuple[Tensor, KV]:
        if self.cfg.checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(block, x, cos, sin, mask, past, use_reentrant=False)
        return block(x, cos, sin, mask, past)

    def forward(self, z: Tensor, c: Tensor | None, action: Tensor | None, future: Tensor) -> Tensor:
        """Teacher-forced prediction of ``future`` (B, F, Nz, latent_dim): step s sees z, future[:, :s].

        Returns predictions (B, F, Nz, latent_dim) aligned with ``future`` (prediction s is for future[:, s]).
        """
        self._check(z, action)
        steps = future.shape[1]
        inputs = [z] + [future[:, s] for s in range(steps - 1)]
        tokens, times, starts = [], [], []
        offset = 0
        for s, z_s in enumerate(inputs):
            block, start = self._block(s, z_s, c, action)
            tokens.append(block)
            starts.append(offset + start)
            times.append(torch.full((block.shape[1],), s, device=z.device))
            offset += block.shape[1]
        x = torch.cat(tokens, dim=1)  # (B, L, dim)
        time = torch.cat(times)  # (L,)
        mask = time.unsqueeze(0) <= time.unsqueeze(1)  # (L, L): query i may see key j
        cos, sin = self._rope(time)
        for blk in self.blocks:
            x, _ = self._run_block(blk, x, cos, sin, mask, None)
        x = self.norm(x)
        idx = torch.tensor(starts, device=z.device).unsqueeze(1) + torch.arange(
            self.num_latents, device=z.device
        )
        return self.latent_out(x[:, idx.flatten()]).unflatten(1, (steps, self.num_latents))

    def rollout(self, z: Tensor, c: Tensor | None, action: Tensor | None, steps: int) -> Tensor:
        """Autoregressive rollout of ``steps`` future states: (B, steps, Nz, latent_dim)."""
        self._check(z, action)
        past: list[KV | None] = [None] * len(self.blocks)
        outputs = []
        z_s = z
        # every token of a block is at the block's time: one (1, head_dim) row of the tables per step
        cos_all, sin_all = self._rope(torch.arange(steps, device=z.device))  # (steps, head_dim)
        for s in range(steps):
            x, start = self._block(s, z_s, c, action)
            cos, sin = cos_all[s : s + 1], sin_all[s : s + 1]
            for i, blk in enumerate(self.blocks):
                x, past[i] = self._run_block(blk, x, cos, sin, None, past[i])
            z_s = self.latent_out(self.norm(x[:, start : start + self.num_latents]))
            outputs.append(z_s)
        if not outputs:
            return z.new_zeros((z.shape[0], 0, *z.shape[1:]))
        return torch.stack(outputs, dim=1)
