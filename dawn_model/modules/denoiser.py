"""World-Conditioned Action Denoiser G: a DiT over per-pose trajectory tokens.

Tokens: one per (mode, pose), M x H of them, pose k at k * dt seconds. Each token is the embedding of the
noisy pose plus a pose-time embedding, a mode embedding and a role query (the proposal query, or the
query of refinement round r); in refinement it also carries the embedding of the previous action
hypothesis a_r at that pose (the "source" of the round). Weights are shared across roles.

There is one refinement query per trained round (``refine_queries`` = the stage-4 training rounds R), so
every query the loop can use has been trained: round r >= R reuses the last one, q_ref[R - 1]. The
memory's per-step time embeddings likewise cover exactly the trained rollout steps.

Each block applies 9-way adaLN-Zero: the conditioning vector (timestep + ego status / command) yields
shift, scale and gate for the self-attention over all M*H tokens, the cross-attention to the memory
(condition tokens and latent world tokens: the context z for the proposal, the rolled-out world z_fut in
refinement), and the MLP. There is no extra unmodulated MLP. The modulation and the final adaLN layer are
zero-initialised, so an untrained block is the identity on its residual stream.

The memory may be shared by all modes (B, S, dim) or given per mode (B, M, S, dim) when every mode has its
own rolled-out world.

What a solve (and the interaction loop around it) would otherwise recompute is computed once and passed
back in: the memory's cross-attention keys / values (``project_memory``, fixed over a solve's steps), the
role tokens (query, pose / mode embeddings and the hypothesis embedding, fixed over a solve) and, in
``Conditions``, the memory's condition tokens and every timestep's adaLN modulation (fixed for one set of
condition tokens c, so shared by the proposal and every round).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dawn_model.config import DenoiserConfig
from dawn_model.modules.conditioning import NUM_CONDITION_TOKENS, TimestepEmbedder
from dawn_model.modules.layers import MLP, Attention, modulate

PROPOSAL = -1  # role index of the proposal query; refinement round r uses role r >= 0

Chunks = tuple[Tensor, ...]  # adaLN chunks, each (B, dim)


@dataclass(frozen=True)
class Modulation:
    """The adaLN modulation at one timestep: the 9 chunks of every block and the final layer's 2."""

    blocks: tuple[Chunks, ...]
    final: Chunks


class DiTBlock(nn.Module):
    """adaLN-Zero block: modulated self-attention, modulated cross-attention, modulated MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, qkv_bias: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, heads, qkv_bias=qkv_bias)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.cross = Attention(dim, heads, qkv_bias=qkv_bias)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(dim, int(dim * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim))

    def modulation(self, cond: Tensor) -> Chunks:
        """The 9 adaLN chunks (each (B, dim)) of the conditioning vector cond (B, dim)."""
        return self.adaLN_modulation(cond).chunk(9, dim=-1)

    def forward(self, x: Tensor, mod: Chunks, memory_kv: tuple[Tensor, Tensor], modes: int) -> Tensor:
        """x (B, M*H, dim); mod from ``modulation``; memory_kv from ``cross.project_context``."""
        (shift_sa, scale_sa, gate_sa, shift_ca, scale_ca, gate_ca, shift_mlp, scale_mlp, gate_mlp) = mod
        x = x + gate_sa.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift_sa, scale_sa))
        h = modulate(self.norm2(x), shift_ca, scale_ca)
        k, v = memory_kv
        if k.shape[0] != x.shape[0]:  # per-mode memory: each mode's tokens read their own world
            b, n, d = h.shape
            h = self.cross(h.reshape(b * modes, n // modes, d), kv=(k, v)).reshape(b, n, d)
        else:
            h = self.cross(h, kv=(k, v))
        x = x + gate_ca.unsqueeze(1) * h
        return x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm3(x), shift_mlp, scale_mlp))


class FinalLayer(nn.Module):
    """Final adaLN (zero-initialised shift / scale) producing the denoised action states."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def modulation(self, cond: Tensor) -> Chunks:
        return self.adaLN_modulation(cond).chunk(2, dim=-1)

    def forward(self, x: Tensor, mod: Chunks) -> Tensor:
        shift, scale = mod
        return modulate(self.norm(x), shift, scale)


class ActionDenoiser(nn.Module):
    """G(q, c, memory, a_r): noisy trajectories (B, M, H, 3) at timestep t -> action states (B, M, H, dim)."""

    SOURCE_CONDITION, SOURCE_CONTEXT, SOURCE_FUTURE = 0, 1, 2

    def __init__(
        self,
        cfg: DenoiserConfig,
        poses: int,
        latent_dim: int,
        num_latents: int,
        cond_dim: int,
        future_steps: int,
        refine_queries: int,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.poses = poses
        self.modes = cfg.modes
        self.num_latents = num_latents
        self.future_steps = future_steps
        d = cfg.dim
        # action tokens
        self.traj_in = MLP(3, d, d)
        self.pose_pos = nn.Parameter(torch.zeros(1, 1, poses, d))
        self.mode_embed = nn.Parameter(torch.zeros(1, cfg.modes, 1, d))
        self.q_prop = nn.Parameter(torch.zeros(1, 1, poses, d))
        self.refinement = refine_queries > 0
        if self.refinement:
            self.q_ref = nn.Parameter(torch.zeros(refine_queries, 1, 1, poses, d))
            self.hypothesis_in = MLP(3, d, d)
        # memory tokens
        self.cond_in = nn.Linear(cond_dim, d)
        self.latent_in = nn.Linear(latent_dim, d)
        self.source = nn.Parameter(torch.zeros(3, d))
        self.slot = nn.Parameter(torch.zeros(num_latents, d))
        # per-step time embedding of rolled-out worlds, one per trained rollout step (a planner that only
        # reads the context has none)
        self.future_time = nn.Parameter(torch.zeros(future_steps, 1, d)) if future_steps else None
        self.memory_norm = nn.LayerNorm(d)
        # conditioning vector
        self.t_embed = TimestepEmbedder(d)
        self.cond_vec = nn.Linear(NUM_CONDITION_TOKENS * cond_dim, d)
        self.blocks = nn.ModuleList(
            [DiTBlock(d, cfg.heads, cfg.mlp_ratio, cfg.qkv_bias) for _ in range(cfg.depth)]
        )
        self.final = FinalLayer(d)
        self._init_weights()

    def _init_weights(self) -> None:
        timestep_mlp = set(self.t_embed.modules())  # keeps DiT's N(0, 0.02) initialisation
        for m in self.modules():
            if isinstance(m, nn.Linear) and m not in timestep_mlp:
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for p in (self.pose_pos, self.mode_embed, self.q_prop, self.source, self.slot):
            nn.init.normal_(p, std=0.02)
        if self.future_time is not None:
            nn.init.normal_(self.future_time, std=0.02)
        if self.refinement:
            nn.init.normal_(self.q_ref, std=0.02)
        # adaLN-Zero: every modulation starts at zero, so blocks start as the identity
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final.adaLN_modulation[-1].bias)

    # memory -----------------------------------------------------------------------------------------
    def condition_memory(self, c: Tensor) -> Tensor:
        """The memory's condition tokens (B, Nc, dim) from condition tokens c (B, Nc, cond_dim)."""
        return self.cond_in(c) + self.source[self.SOURCE_CONDITION]

    def memory(
        self,
        c: Tensor | Conditions,
        context: Tensor | None = None,
        future: Tensor | None = None,
    ) -> Tensor:
        """Cross-attention memory from condition tokens c (B, Nc, cond_dim) and exactly one latent source.

        c may be the ``Conditions`` of those tokens, whose condition memory is then reused.
        context: z (B, Nz, latent_dim) -> memory (B, Nc + Nz, dim).
        future: z_fut (B, F, Nz, latent_dim) or per mode (B, M, F, Nz, latent_dim)
        -> memory (B, Nc + F*Nz, dim) or (B, M, Nc + F*Nz, dim).
        """
        if (context is None) == (future is None):
            raise ValueError("give the denoiser memory either the context latents or the future latents")
        cond = c.memory if isinstance(c, Conditions) else self.condition_memory(c)  # (B, Nc, dim)
        if context is not None:
            lat = self.latent_in(context) + self.slot + self.source[self.SOURCE_CONTEXT]
            return self.memory_norm(torch.cat((cond, lat), dim=1))
        steps = future.shape[-3]
        if self.future_time is None or steps > self.future_steps:
            raise ValueError(f"denoiser knows {self.future_steps} future steps, got {steps}")
        lat = self.latent_in(future) + self.slot + self.future_time[:steps] + self.source[self.SOURCE_FUTURE]
        lat = lat.flatten(-3, -2)  # (..., F*Nz, dim)
        if lat.ndim == 4:  # per mode
            cond = cond.unsqueeze(1).expand(-1, lat.shape[1], -1, -1)
        return self.memory_norm(torch.cat((cond, lat), dim=-2))

    def project_memory(self, memory: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Per-block cross-attention keys / values of a memory, computed once per solve.

        memory (B, S, dim) or (B, M, S, dim) -> per block (k, v), each (B or B*M, heads, S, head_dim).
        """
        flat = memory.flatten(0, 1) if memory.ndim == 4 else memory
        return [block.cross.project_context(flat) for block in self.blocks]

    def conditioning(self, t: Tensor, c: Tensor) -> Tensor:
        """adaLN conditioning vector (B, dim) from timesteps t (B,) and condition tokens c (B, Nc, D)."""
        return self.t_embed(t) + self.cond_vec(c.flatten(1))

    def modulation(self, t: Tensor, c: Tensor, cond_vec: Tensor | None = None) -> Modulation:
        """Every layer's adaLN modulation at timesteps t (B,) for condition tokens c (B, Nc, D);
        cond_vec: ``cond_vec(c)`` when already computed."""
        vec = self.cond_vec(c.flatten(1)) if cond_vec is None else cond_vec
        cond = self.t_embed(t) + vec
        return Modulation(tuple(block.modulation(cond) for block in self.blocks), self.final.modulation(cond))

    def role_tokens(self, role: int, hypothesis: Tensor | None) -> Tensor:
        """What each action token adds to its noisy pose (B or 1, M, H, dim): pose-time and mode
        embeddings, the role's query and, in refinement, the embedding of the hypothesis (B, M, H, 3)."""
        x = self.pose_pos + self.mode_embed
        if role == PROPOSAL:
            return x + self.q_prop
        if not self.refinement:
            raise ValueError("this denoiser was built without refinement roles")
        if hypothesis is None:
            raise ValueError("refinement needs the previous action hypothesis")
        query = self.q_ref[min(role, self.q_ref.shape[0] - 1)]
        return x + query + self.hypothesis_in(hypothesis.to(query.dtype))  # the weights' dtype

    # denoising --------------------------------------------------------------------------------------
    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        c: Tensor,
        memory_kv: list[tuple[Tensor, Tensor]],
        role: int = PROPOSAL,
        hypothesis: Tensor | None = None,
        *,
        modulation: Modulation | None = None,
        tokens: Tensor | None = None,
    ) -> Tensor:
        """x_t (B, M, H, 3) noisy normalised trajectories, t (B,) timesteps, c (B, Nc, cond_dim).

        role: PROPOSAL or refinement round r >= 0; hypothesis (B, M, H, 3) is a_r, required in refinement.
        Round r reads query q_ref[min(r, R - 1)]: rounds beyond the trained ones repeat the last.
        modulation (of t and c) and tokens (``role_tokens`` of role and hypothesis) may be given when
        already computed; they are then not recomputed from t, c, role and hypothesis.
        Returns the action states (B, M, H, dim).
        """
        b, m, h, _ = x_t.shape
        if (m, h) != (self.modes, self.poses):
            raise ValueError(f"denoiser expects (B, {self.modes}, {self.poses}, 3), got {tuple(x_t.shape)}")
        x = self.traj_in(x_t) + (self.role_tokens(role, hypothesis) if tokens is None else tokens)
        mod = self.modulation(t, c) if modulation is None else modulation
        x = x.flatten(1, 2)  # (B, M*H, dim), from (B, M, H, dim)
        for block, block_mod, kv in zip(self.blocks, mod.blocks, memory_kv, strict=True):
            x = block(x, block_mod, kv, m)
        return self.final(x, mod.final).unflatten(1, (m, h))


@dataclass
class Conditions:
    """What every solve for one set of condition tokens c shares (the proposal and every round of one
    interaction): the memory's condition tokens, ``cond_vec(c)`` and each timestep's adaLN modulation,
    computed at its first use. Built for one denoiser (and one autocast setting)."""

    denoiser: ActionDenoiser
    c: Tensor  # (B, Nc, cond_dim)
    memory: Tensor = field(init=False)  # (B, Nc, dim)
    vector: Tensor = field(init=False)  # (B, dim)
    _modulations: dict[int, Modulation] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.memory = self.denoiser.condition_memory(self.c)
        self.vector = self.denoiser.cond_vec(self.c.flatten(1))

    def modulation(self, t: Tensor) -> Modulation:
        """The modulation at the integer timestep t (a scalar tensor), for every sample."""
        key = int(t)
        if key not in self._modulations:
            ts = t.to(self.c.device).expand(self.c.shape[0])
            self._modulations[key] = self.denoiser.modulation(ts, self.c, self.vector)
        return self._modulations[key]
