"""The DAWN model: encoder, resampler, world predictor, action denoiser and head, and their interaction.

Inference (the paper's Algorithm "DAWN Inference"):

    z = R(E(o));  c = C(l)                          once per sample
    a_0 = G(q_init, c, z)                           proposal (or a_0 = a trajectory prompt)
    for k < K:
        z_fut = P(z, c, a_k)                        short latent rollout over T_w
        a_{k+1} = G(q_ref_k, c, z_fut, a_k)         refinement
    tau = H(a_K)

Every G call is a full DPM-Solver++ solve over M modes at once, from Gaussian noise or, with mode anchors
([model.denoiser] anchors), from each mode's anchor trajectory noised to the diffusion's truncation (a
refinement with ``refine_start = "hypothesis"`` starts from a_k instead, so each round corrects the
last). a_k is the denoised trajectory set of round k (normalised, (B, M, H, 3)) together with the action
states it was decoded from.
With ``rollout_modes = "all"`` each mode gets its own world rollout and its refinement tokens read only
their own world; with ``"best"`` only the top-scoring mode is rolled out and its world is shared.

Ablations: ``rounds`` (K), ``horizon_s`` (T_w; 0 means no rollout, refinement then reads the context z),
``world_to_action = False`` (refinement reads the context z instead of z_fut), ``action_to_world = False``
(the rollout ignores a_k, so every round sees the same world), and the resampler's ``num_latents``.

Training forward of stage 4 (Algorithm "DAWN Training"): the proposal and R refinement rounds are each
trained as one denoising step at a random timestep (noised ground truth -> clean trajectory, planning
loss; with anchors: noised anchors -> the ground truth for the mode whose anchor is nearest to it, which is
also the classification target, as in truncated-diffusion planners). The hypothesis a_r passed on to the
next round is, per ``train_hypotheses``, either that step's detached prediction ("one_step", cheap) or a
no-grad solve exactly as at inference ("solver"). Each
round's rollout z_fut^(r) = P(z, c, a_r) keeps its gradient, so the planning loss of the refinement also
trains the predictor, and the world loss compares to z_target the rollout of the mode closest to the
ground truth (the maneuver that was actually driven).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dawn_model.config import ModelConfig
from dawn_model.diffusion import Diffusion
from dawn_model.losses import assign_modes, planning_loss, reconstruction_loss, valid_poses, world_loss
from dawn_model.modules.action_head import ActionHead
from dawn_model.modules.conditioning import ConditionEncoder
from dawn_model.modules.denoiser import PROPOSAL, ActionDenoiser
from dawn_model.modules.encoder import VJEPA2Encoder
from dawn_model.modules.predictor import WorldPredictor
from dawn_model.modules.resampler import AutoEncoderResampler
from dawn_model.trajectory import TrajectoryNormalizer, kmeans_anchors


@dataclass
class ActionState:
    """One action hypothesis a_k over all modes."""

    trajectory: Tensor  # (B, M, H, 3) normalised
    logits: Tensor  # (B, M) mode scores
    states: Tensor | None = None  # (B, M, H, dim) denoised action states; None for a trajectory prompt


@dataclass
class PlanOutput:
    trajectory: Tensor  # (B, H, 3) metres: the top-scoring mode
    modes: Tensor  # (B, M, H, 3) metres
    scores: Tensor  # (B, M) mode probabilities
    hypotheses: list[Tensor] = field(default_factory=list)  # a_0 ... a_K, each (B, M, H, 3) metres
    hypothesis_scores: list[Tensor] = field(default_factory=list)  # a_0 ... a_K: (B, M) mode probabilities
    worlds: list[Tensor] = field(default_factory=list)  # z_fut per round: (B, M, F, Nz, D) or (B, F, Nz, D)


def encode_clip(encoder: nn.Module, resampler: AutoEncoderResampler, video: Tensor) -> Tensor:
    """z = R(E(video)): video (B, 3, T, H, W) -> latent world tokens (B, Nz, latent_dim).

    The same function serves the student (context z) and the EMA teacher (targets: z_target[:, f] is the
    teacher's encoding of the clip that ends at future frame f).
    """
    return resampler.encode(encoder(video))


def _noise(shape: tuple[int, ...], device: torch.device, generator: torch.Generator | None) -> Tensor:
    source = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=source, dtype=torch.float32).to(device)


class DAWN(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        enc, res, den = cfg.encoder, cfg.resampler, cfg.denoiser
        poses = cfg.trajectory.poses
        cond_dim = den.dim
        self.encoder = VJEPA2Encoder(enc)
        self.resampler = AutoEncoderResampler(res, in_dim=enc.dim, num_tokens=enc.num_tokens)
        self.conditioning = ConditionEncoder(cfg.conditioning, cond_dim)
        self.predictor = WorldPredictor(cfg.predictor, res.latent_dim, cond_dim, res.num_latents, poses)
        self.denoiser = ActionDenoiser(
            den, poses, res.latent_dim, res.num_latents, cond_dim, future_steps=cfg.predictor.target_frames
        )
        self.action_head = ActionHead(den.dim)
        if res.aux_planner:  # stage 2 only: keeps the resampler's bottleneck action-relevant
            self.aux_denoiser = ActionDenoiser(
                den, poses, res.latent_dim, res.num_latents, cond_dim, future_steps=0, refinement=False
            )
            self.aux_head = ActionHead(den.dim)
        self.normalizer = TrajectoryNormalizer(poses, cfg.trajectory.mean, cfg.trajectory.std)
        if den.anchors:  # (M, H, 3) metres; until fitted every anchor is the configured mean trajectory
            self.register_buffer("anchors", self.normalizer.mean.unsqueeze(0).repeat(den.modes, 1, 1))
        self.diffusion = Diffusion(cfg.diffusion)

    @property
    def device(self) -> torch.device:
        return self.normalizer.mean.device

    @torch.no_grad()
    def fit_trajectories(self, trajs: Tensor) -> None:
        """Fit the normaliser (and the mode anchors, when used) to training futures (N, H, 3) metres."""
        self.normalizer.fit(trajs)
        if self.cfg.denoiser.anchors:
            self.anchors.copy_(kmeans_anchors(trajs, self.cfg.denoiser.modes).to(self.anchors))

    def mode_prior(self, batch: int, hypothesis: Tensor | None = None) -> Tensor | None:
        """Normalised trajectories (B, M, H, 3) a solve or training step starts from; None: pure noise.

        The anchors, or in refinement with ``refine_start = "hypothesis"`` the previous hypothesis a_k.
        """
        if hypothesis is not None and self.cfg.denoiser.refine_start == "hypothesis":
            return hypothesis
        if not self.cfg.denoiser.anchors:
            return None
        return self.normalizer.normalize(self.anchors).unsqueeze(0).expand(batch, -1, -1, -1)

    def anchor_assignment(self, trajectory: Tensor, valid: Tensor) -> Tensor | None:
        """Mode whose anchor is nearest to each ground truth (B,) long; None without anchors."""
        if not self.cfg.denoiser.anchors:
            return None
        anchors = self.anchors.unsqueeze(0).expand(trajectory.shape[0], -1, -1, -1)
        return assign_modes(anchors, torch.nan_to_num(trajectory.to(anchors.dtype)), valid)

    # building blocks -----------------------------------------------------------------------------------
    def encode(self, video: Tensor) -> Tensor:
        """Student z = R_stu(E_stu(o)): video (B, 3, T, H, W) -> (B, Nz, latent_dim)."""
        return encode_clip(self.encoder, self.resampler, video)

    def solve(
        self,
        c: Tensor,
        memory: Tensor,
        role: int = PROPOSAL,
        hypothesis: Tensor | None = None,
        generator: torch.Generator | None = None,
        planner: tuple[ActionDenoiser, ActionHead] | None = None,
    ) -> ActionState:
        """One denoiser solve: ``sample_steps`` DPM-Solver++ steps from noise -> ActionState.

        c (B, Nc, cond_dim); memory from ``denoiser.memory``; hypothesis (B, M, H, 3) for refinement roles.
        """
        denoiser, head = planner or (self.denoiser, self.action_head)
        b = c.shape[0]
        kv = denoiser.project_memory(memory)  # the world does not change across solver steps
        last: dict[str, Tensor] = {}

        def model_fn(x: Tensor, t: Tensor) -> Tensor:
            states = denoiser(x, t.to(c.device).expand(b), c, kv, role, hypothesis)
            poses, logits = head(states)
            last["states"], last["logits"] = states, logits
            return poses

        noise = _noise((b, denoiser.modes, denoiser.poses, 3), c.device, generator)
        x0 = self.diffusion.sample(model_fn, self.diffusion.initial(noise, self.mode_prior(b, hypothesis)))
        return ActionState(trajectory=x0, logits=last["logits"].float(), states=last["states"])

    def decode(self, state: ActionState) -> tuple[Tensor, Tensor]:
        """tau = H(a_K): action states -> trajectories (B, M, H, 3) metres and mode logits (B, M)."""
        if state.states is None:
            return self.normalizer.denormalize(state.trajectory), state.logits
        poses, logits = self.action_head(state.states)
        return self.normalizer.denormalize(poses.float()), logits.float()

    def rollout(
        self, z: Tensor, c: Tensor, hypothesis: ActionState | None, steps: int, rollout_modes: str = "all"
    ) -> Tensor:
        """z_fut = P(z, c, a): (B, M, F, Nz, D) with one world per mode, (B, F, Nz, D) when shared."""
        if hypothesis is None:
            return self.predictor.rollout(z, c, None, steps)
        traj = hypothesis.trajectory  # (B, M, H, 3)
        b, m = traj.shape[:2]
        if rollout_modes == "best":
            best = hypothesis.logits.argmax(dim=1)
            return self.predictor.rollout(z, c, traj[torch.arange(b, device=traj.device), best], steps)
        z_m = z.repeat_interleave(m, dim=0)  # (B*M, Nz, D)
        c_m = c.repeat_interleave(m, dim=0)
        return self.predictor.rollout(z_m, c_m, traj.flatten(0, 1), steps).unflatten(0, (b, m))

    # inference -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def plan(self, video: Tensor, ego_status: Tensor, command: Tensor, **options: object) -> PlanOutput:
        """Plan from the current clip (B, 3, T, H, W); options as in ``interact``."""
        return self.interact(self.encode(video), self.conditioning(ego_status, command), **options)

    @torch.no_grad()
    def plan_from_latents(
        self, z: Tensor, ego_status: Tensor, command: Tensor, **options: object
    ) -> PlanOutput:
        """Plan from cached resampler tokens z (B, Nz, D); options as in ``interact``."""
        return self.interact(z, self.conditioning(ego_status, command), **options)

    def interact(
        self,
        z: Tensor,
        c: Tensor,
        *,
        prompt: Tensor | None = None,
        rounds: int | None = None,
        horizon_s: float | None = None,
        world_to_action: bool | None = None,
        action_to_world: bool | None = None,
        rollout_modes: str | None = None,
        generator: torch.Generator | None = None,
    ) -> PlanOutput:
        """The interaction loop from latents z (B, Nz, D) and condition tokens c (B, Nc, cond_dim).

        prompt: a trajectory (B, H, 3) in metres to refine instead of planning from scratch (needs K >= 1).
        Options left as None take the configured value ([model.interaction]).
        """
        icfg = self.cfg.interaction
        rounds = icfg.rounds if rounds is None else rounds
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        steps = self.cfg.steps_for(icfg.horizon_s if horizon_s is None else horizon_s)
        world_to_action = icfg.world_to_action if world_to_action is None else world_to_action
        action_to_world = icfg.action_to_world if action_to_world is None else action_to_world
        rollout_modes = rollout_modes or icfg.rollout_modes
        if rollout_modes not in ("all", "best"):
            raise ValueError(f"rollout_modes must be 'all' or 'best', got {rollout_modes!r}")
        context = self.denoiser.memory(c, context=z)
        if prompt is None:
            state = self.solve(c, context, PROPOSAL, generator=generator)
        else:
            if rounds < 1:
                raise ValueError("refining a trajectory prompt needs at least one round")
            b, m = z.shape[0], self.cfg.denoiser.modes
            if prompt.shape != (b, self.cfg.trajectory.poses, 3):
                raise ValueError(
                    f"prompt must be (B, {self.cfg.trajectory.poses}, 3), got {tuple(prompt.shape)}"
                )
            traj = self.normalizer.normalize(prompt.to(z.device, torch.float32))
            state = ActionState(
                traj.unsqueeze(1).expand(-1, m, -1, -1), z.new_zeros((b, m), dtype=torch.float32)
            )
        hypotheses, worlds = [state], []
        for k in range(rounds):
            memory = context
            if steps > 0:
                z_fut = self.rollout(z, c, state if action_to_world else None, steps, rollout_modes)
                worlds.append(z_fut)
                if world_to_action:
                    memory = self.denoiser.memory(c, future=z_fut)
            state = self.solve(c, memory, k, state.trajectory, generator)
            hypotheses.append(state)
        modes, logits = self.decode(state)
        scores = logits.softmax(dim=-1)
        best = scores.argmax(dim=-1)
        return PlanOutput(
            trajectory=modes[torch.arange(modes.shape[0], device=modes.device), best],
            modes=modes,
            scores=scores,
            hypotheses=[self.normalizer.denormalize(h.trajectory) for h in hypotheses],
            hypothesis_scores=[h.logits.float().softmax(dim=-1) for h in hypotheses],
            worlds=worlds,
        )

    # training ------------------------------------------------------------------------------------------
    def forward(self, stage: int, **batch: Tensor) -> dict[str, Tensor]:
        """Training losses of a stage (2, 3 or 4) for a batch; ``total`` is the one to minimise."""
        if stage == 2:
            return self.stage2_loss(**batch)
        if stage == 3:
            return self.stage3_loss(**batch)
        if stage == 4:
            return self.stage4_loss(**batch)
        raise ValueError(f"DAWN.forward trains stages 2-4 (stage 1 trains the encoder alone), got {stage}")

    def _targets(self, trajectory: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """Valid-pose mask (B, H) and the normalised ground truth (B, H, 3), zero (the mean) where missing."""
        valid = valid_poses(trajectory, mask)
        x0 = self.normalizer.normalize(torch.nan_to_num(trajectory.float()))
        return valid, torch.where(valid.unsqueeze(-1), x0, torch.zeros_like(x0))

    def _denoise_step(
        self,
        planner: tuple[ActionDenoiser, ActionHead],
        c: Tensor,
        kv: list[tuple[Tensor, Tensor]],
        x0: Tensor,
        role: int,
        hypothesis: Tensor | None,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor]:
        """One training denoising step: predicted x0 (B, M, H, 3) and logits (B, M).

        Every mode is noised from the ground truth, or with anchors from its own anchor."""
        denoiser, head = planner
        b = x0.shape[0]
        t = self.diffusion.sample_timesteps(b, x0.device, generator)
        noise = _noise((b, denoiser.modes, *x0.shape[1:]), x0.device, generator)
        prior = self.mode_prior(b, hypothesis)
        start = x0.unsqueeze(1).expand_as(noise) if prior is None else prior.to(noise.dtype)
        x_t = self.diffusion.add_noise(start, noise, t)
        poses, logits = head(denoiser(x_t, t, c, kv, role, hypothesis))
        return poses, logits

    def stage2_loss(
        self,
        dense: Tensor,
        ego_status: Tensor | None = None,
        command: Tensor | None = None,
        trajectory: Tensor | None = None,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Resampler: reconstruction of dense tokens (B, N, D_enc) + the auxiliary planner on z."""
        lcfg = self.cfg.loss
        z, recon = self.resampler(dense)
        rec = reconstruction_loss(recon, dense.detach(), lcfg.reconstruction_distance)
        out = {"reconstruction": rec}
        total = lcfg.reconstruction * rec
        if self.cfg.resampler.aux_planner and trajectory is not None:
            if ego_status is None or command is None:
                raise ValueError("the auxiliary planner needs ego_status and command")
            planner = (self.aux_denoiser, self.aux_head)
            c = self.conditioning(ego_status, command)
            valid, x0 = self._targets(trajectory, mask)
            kv = self.aux_denoiser.project_memory(self.aux_denoiser.memory(c, context=z))
            poses, logits = self._denoise_step(planner, c, kv, x0, PROPOSAL, None, generator)
            plan = planning_loss(
                self.normalizer.denormalize(poses),
                logits,
                trajectory,
                lcfg,
                self.cfg.trajectory.dt,
                valid,
                self.anchor_assignment(trajectory, valid),
            )
            out["aux_planning"], out["aux_l2"] = plan["total"], plan["l2"]
            total = total + lcfg.aux_planning * plan["total"]
        out["total"] = total
        return out

    def stage3_loss(
        self,
        z: Tensor,
        ego_status: Tensor,
        command: Tensor,
        z_target: Tensor,
        trajectory: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """World predictor, teacher-forced: z (B, Nz, D), z_target (B, F, Nz, D) -> L_WM.

        Without ``trajectory`` the predictor is trained action-free (P(z, c), as in the paper's stage 3);
        with it, each transition is conditioned on the recorded pose.
        """
        c = self.conditioning(ego_status, command)
        action = None
        if trajectory is not None:
            _, action = self._targets(trajectory, mask)
        steps = min(z_target.shape[1], self.cfg.predictor.target_frames)
        pred = self.predictor(z, c, action, z_target[:, :steps])
        loss = world_loss(pred, z_target[:, :steps], self.cfg.loss.world_distance)
        return {"total": self.cfg.loss.world * loss, "world": loss}

    def stage4_loss(
        self,
        z: Tensor,
        ego_status: Tensor,
        command: Tensor,
        trajectory: Tensor,
        z_target: Tensor,
        mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Joint world-action training: proposal + R refinement rounds, world loss + planning loss.

        z (B, Nz, D) cached student latents, trajectory (B, H, 3) metres (NaN / mask for missing poses),
        z_target (B, F >= T_w steps, Nz, D) teacher latents of the future frames.
        """
        cfg, lcfg, icfg = self.cfg, self.cfg.loss, self.cfg.interaction
        steps, dt = cfg.rollout_steps, cfg.trajectory.dt
        if steps > z_target.shape[1]:
            raise ValueError(f"horizon needs {steps} future latents, z_target has {z_target.shape[1]}")
        planner = (self.denoiser, self.action_head)
        c = self.conditioning(ego_status, command)
        valid, x0 = self._targets(trajectory, mask)
        context = self.denoiser.memory(c, context=z)
        context_kv = self.denoiser.project_memory(context)
        assigned = self.anchor_assignment(trajectory, valid)

        def plan_terms(poses: Tensor, logits: Tensor) -> dict[str, Tensor]:
            return planning_loss(
                self.normalizer.denormalize(poses), logits, trajectory, lcfg, dt, valid, assigned
            )

        def next_hypothesis(poses: Tensor, logits: Tensor, memory: Tensor, role: int, prev: Tensor | None):
            if icfg.train_hypotheses == "one_step":
                return ActionState(poses.detach().float(), logits.detach().float())
            with torch.no_grad():
                return self.solve(c, memory.detach(), role, prev, generator)

        poses, logits = self._denoise_step(planner, c, context_kv, x0, PROPOSAL, None, generator)
        rounds = [plan_terms(poses, logits)]
        hypothesis = next_hypothesis(poses, logits, context, PROPOSAL, None)
        world_terms = []
        for r in range(icfg.train_rounds):
            memory = context
            if steps > 0:
                z_fut = self.rollout(
                    z, c, hypothesis if icfg.action_to_world else None, steps, icfg.rollout_modes
                )
                if z_fut.ndim == 5:  # one world per mode: supervise the mode nearest the driven trajectory
                    nearest = assign_modes(
                        self.normalizer.denormalize(hypothesis.trajectory), trajectory.nan_to_num(), valid
                    )
                    supervised = z_fut[torch.arange(z_fut.shape[0], device=z.device), nearest]
                else:
                    supervised = z_fut
                world_terms.append(world_loss(supervised, z_target[:, :steps], lcfg.world_distance))
                if icfg.world_to_action:
                    memory = self.denoiser.memory(c, future=z_fut)
            kv = context_kv if memory is context else self.denoiser.project_memory(memory)
            poses, logits = self._denoise_step(planner, c, kv, x0, r, hypothesis.trajectory, generator)
            rounds.append(plan_terms(poses, logits))
            hypothesis = next_hypothesis(poses, logits, memory, r, hypothesis.trajectory)
        planning = torch.stack([t["total"] for t in rounds]).mean()
        world = torch.stack(world_terms).mean() if world_terms else planning.new_zeros(())
        out = {
            "total": planning + lcfg.world * world,
            "planning": planning,
            "world": world,
            "proposal_l2": rounds[0]["l2"],
            "l2": rounds[-1]["l2"],
        }
        for key in ("classification", "regression", "velocity", "yaw"):
            out[key] = torch.stack([t[key] for t in rounds]).mean()
        return out
