"""Auto-Encoder Resampler: a token-space bottleneck between the dense encoder tokens and the latent world.

Encoder: ``num_latents`` learnable queries read the dense tokens (plus a learnable positional embedding)
through ``encoder_layers`` blocks of cross-attention, self-attention among the latents and an MLP; the
result, projected to ``latent_dim``, is the latent world z. Decoder: one learnable query per dense token
position reads z back through ``decoder_layers`` blocks of the same kind and reconstructs the dense
tokens; it is only needed for the stage-2 reconstruction loss, so it is a module of its own that the
inference model does not hold. No dropout anywhere.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dawn_model.config import ResamplerConfig
from dawn_model.modules.layers import MLP, Attention


class ResamplerBlock(nn.Module):
    """Pre-norm: queries += CrossAttn(queries, context); queries += SelfAttn; queries += MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(dim)
        self.cross = Attention(dim, heads)
        self.norm_self = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = x + self.cross(self.norm_q(x), self.norm_ctx(context))
        x = x + self.attn(self.norm_self(x))
        return x + self.mlp(self.norm_mlp(x))


class AutoEncoderResampler(nn.Module):
    """R: dense tokens (B, N, in_dim) -> latent world tokens z (B, num_latents, latent_dim).

    The encoder half of the auto-encoder, the part inference runs; its decoder (``ResamplerDecoder``)
    exists only while stage 2 trains it.
    """

    def __init__(self, cfg: ResamplerConfig, in_dim: int, num_tokens: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_tokens = num_tokens
        d = cfg.dim
        self.in_proj = nn.Linear(in_dim, d)
        self.dense_pos = nn.Parameter(torch.zeros(1, num_tokens, d))
        self.latents = nn.Parameter(torch.zeros(1, cfg.num_latents, d))
        self.encoder = nn.ModuleList(
            [ResamplerBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.encoder_layers)]
        )
        self.norm = nn.LayerNorm(d)
        self.to_latent = nn.Linear(d, cfg.latent_dim)
        _init_weights(self, (self.dense_pos, self.latents))

    def encode(self, dense: Tensor) -> Tensor:
        """dense (B, N, in_dim) -> z (B, num_latents, latent_dim)."""
        if dense.ndim != 3 or dense.shape[1] != self.num_tokens:
            raise ValueError(
                f"resampler expects ({self.num_tokens} tokens) (B, N, D), got {tuple(dense.shape)}"
            )
        context = self.in_proj(dense) + self.dense_pos  # (B, N, dim)
        x = self.latents.expand(dense.shape[0], -1, -1)
        for block in self.encoder:
            x = block(x, context)
        return self.to_latent(self.norm(x))

    def forward(self, dense: Tensor) -> Tensor:
        return self.encode(dense)


class ResamplerDecoder(nn.Module):
    """z (B, num_latents, latent_dim) -> reconstructed dense tokens (B, N, in_dim): one learnable query per
    dense token position reads z back. Stage 2's reconstruction loss is its only use."""

    def __init__(self, cfg: ResamplerConfig, in_dim: int, num_tokens: int) -> None:
        super().__init__()
        d = cfg.dim
        self.from_latent = nn.Linear(cfg.latent_dim, d)
        self.latent_pos = nn.Parameter(torch.zeros(1, cfg.num_latents, d))
        self.dense_queries = nn.Parameter(torch.zeros(1, num_tokens, d))
        self.decoder = nn.ModuleList(
            [ResamplerBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.decoder_layers)]
        )
        self.dec_norm = nn.LayerNorm(d)
        self.out_proj = nn.Linear(d, in_dim)
        _init_weights(self, (self.latent_pos, self.dense_queries))

    def forward(self, z: Tensor) -> Tensor:
        context = self.from_latent(z) + self.latent_pos  # (B, Nz, dim)
        x = self.dense_queries.expand(z.shape[0], -1, -1)
        for block in self.decoder:
            x = block(x, context)
        return self.out_proj(self.dec_norm(x))


def _init_weights(module: nn.Module, embeddings: tuple[nn.Parameter, ...]) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    for p in embeddings:
        nn.init.trunc_normal_(p, std=0.02)
