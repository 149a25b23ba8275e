"""The DAWN model for inference: encoder, resampler, world predictor, action denoiser and head, and their
interaction. The training objectives of stages 2-4 live with their stages (``dawn_model/train``).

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
last, in ``[model.diffusion] refine_steps`` solver steps). What does not change between the solves of
one sample is computed once per interaction (the condition tokens' memory part, each timestep's adaLN
modulation: ``Conditions``) or once per solve (the memory's cross-attention keys / values, the role
tokens). a_k is the denoised trajectory set of round k (normalised, (B, M, H, 3)) together with the action
states it was decoded from.
With ``rollout_modes = "all"`` each mode gets its own world rollout and its refinement tokens read only
their own world; with ``"best"`` only the top-scoring mode is rolled out and its world is shared.

The model is built for the way it was trained ([model.interaction], [model.resampler] enabled), and holds
nothing else: a proposal-only model (train_rounds = 0) has no predictor and no refinement queries, a
"one rollout then one plan" model (interactive = false) has no refinement, a "backbone only" model
(no resampler) plans from the dense encoder tokens. Each refinement round r < R (the trained rounds) has
its own query; a round k >= R repeats the last trained one, q_ref[R - 1].

Inference-time switches (``interact`` options) can only take trained parts away: fewer rounds, a shorter
rollout (T_w = 0: the proposal only), world -> action off (refinement reads the context z instead of
z_fut), action -> world off (the rollout ignores a_k, so every round sees the same world). A switch that
would use an untrained part (more rollout steps than trained, a coupling direction the model was trained
without, refinement on a proposal-only model) is refused.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dawn_model.config import ModelConfig
from dawn_model.diffusion import Diffusion
from dawn_model.modules.action_head import ActionHead
from dawn_model.modules.conditioning import ConditionEncoder
from dawn_model.modules.denoiser import PROPOSAL, ActionDenoiser, Conditions
from dawn_model.modules.encoder import VJEPA2Encoder
from dawn_model.modules.predictor import WorldPredictor
from dawn_model.modules.resampler import AutoEncoderResampler
from dawn_model.trajectory import TrajectoryNormalizer, kmeans_anchors

Memory = Tensor  # denoiser cross-attention memory, from ``ActionDenoiser.memory``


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


@dataclass(frozen=True)
class Interaction:
    """The settings of one run of the interaction loop, checked against what the model was trained for."""

    rounds: int  # K refinement rounds (interactive), or 1: the one plan of "one rollout then one plan"
    steps: int  # rollout steps (T_w / dt)
    world_to_action: bool
    action_to_world: bool
    rollout_modes: str


class DAWN(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        enc, res, den, icfg = cfg.encoder, cfg.resampler, cfg.denoiser, cfg.interaction
        poses = cfg.trajectory.poses
        cond_dim = den.dim
        tokens, width = cfg.context_shape
        self.encoder = VJEPA2Encoder(enc)
        self.resampler = (
            AutoEncoderResampler(res, in_dim=enc.dim, num_tokens=enc.num_tokens) if res.enabled else None
        )
        self.conditioning = ConditionEncoder(cfg.conditioning, cond_dim)
        self.predictor = (
            WorldPredictor(cfg.predictor, width, cond_dim, tokens, poses) if icfg.uses_predictor else None
        )
        reads_future = icfg.uses_predictor and (icfg.world_to_action or not icfg.interactive)
        self.denoiser = ActionDenoiser(
            den,
            poses,
            width,
            tokens,
            cond_dim,
            future_steps=cfg.rollout_steps if reads_future else 0,
            refine_queries=icfg.train_rounds if icfg.refines else 0,
        )
        self.action_head = ActionHead(den.dim)
        self.normalizer = TrajectoryNormalizer(poses, cfg.trajectory.mean, cfg.trajectory.std)
        if den.anchors:  # (M, H, 3) metres; until fitted every anchor is the configured mean trajectory
            self.register_buffer("anchors", self.normalizer.mean.unsqueeze(0).repeat(den.modes, 1, 1))
        self.diffusion = Diffusion(cfg.diffusion)
        self.refine_diffusion = self._refine_diffusion()

    def _refine_diffusion(self) -> Diffusion:
        """The sampler of refinements from the hypothesis: they start near their answer (refine_steps)."""
        steps = self.cfg.diffusion.refinement_steps
        return self.diffusion if steps == self.diffusion.steps else Diffusion(self.cfg.diffusion, steps=steps)

    def set_refine_steps(self, steps: int) -> None:
        """Solve refinements from the hypothesis in ``steps`` solver steps (0: sample_steps), as
        ``[model.diffusion] refine_steps`` would: an inference-time setting, no weight depends on it.
        Raises ``ValueError`` where the configuration refuses it."""
        diffusion = dataclasses.replace(self.cfg.diffusion, refine_steps=steps)
        self.cfg = dataclasses.replace(self.cfg, diffusion=diffusion)  # validated as a pipeline's is
        self.refine_diffusion = self._refine_diffusion()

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

    # building blocks -----------------------------------------------------------------------------------
    def encode(self, video: Tensor) -> Tensor:
        """Student context z = R_stu(E_stu(o)): video (B, 3, T, H, W) -> (B, Nz, latent_dim); without a
        resampler the dense encoder tokens (B, N, enc_dim)."""
        dense = self.encoder(video)
        return dense if self.resampler is None else self.resampler.encode(dense)

    def solve(
        self,
        c: Tensor | Conditions,
        memory: Memory,
        role: int = PROPOSAL,
        hypothesis: Tensor | None = None,
        generator: torch.Generator | None = None,
        planner: tuple[ActionDenoiser, ActionHead] | None = None,
    ) -> ActionState:
        """One denoiser solve: DPM-Solver++ from noise -> ActionState, in ``sample_steps`` steps, or in
        ``refine_steps`` when it starts from the hypothesis (refinement with refine_start = "hypothesis").

        c (B, Nc, cond_dim), or its ``Conditions`` for the solving denoiser to reuse across solves; memory
        from ``denoiser.memory``; hypothesis (B, M, H, 3) for refinement roles.
        """
        denoiser, head = planner or (self.denoiser, self.action_head)
        conditions = c if isinstance(c, Conditions) else Conditions(denoiser, c)
        if conditions.denoiser is not denoiser:
            raise ValueError("the conditions were computed for another denoiser")
        c = conditions.c
        b = c.shape[0]
        kv = denoiser.project_memory(memory)  # the world does not change across solver steps
        prior = self.mode_prior(b, hypothesis)
        from_hypothesis = hypothesis is not None and prior is hypothesis
        diffusion = self.refine_diffusion if from_hypothesis else self.diffusion
        tokens = denoiser.role_tokens(role, hypothesis)  # fixed over the solve
        last: dict[str, Tensor] = {}

        def model_fn(x: Tensor, t: Tensor) -> Tensor:
            mod = conditions.modulation(t)
            ts = t.to(c.device).expand(b)
            states = denoiser(x, ts, c, kv, role, hypothesis, modulation=mod, tokens=tokens)
            poses, logits = head(states)
            last["states"], last["logits"] = states, logits
            return poses

        noise = _noise((b, denoiser.modes, denoiser.poses, 3), c.device, generator)
        x0 = diffusion.sample(model_fn, diffusion.initial(noise, prior))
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
        if self.predictor is None:
            raise ValueError("this model has no world predictor (it was trained as the proposal only)")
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
        """Plan from cached context tokens z (B, Nz, D); options as in ``interact``."""
        return self.interact(z, self.conditioning(ego_status, command), **options)

    def interaction(
        self,
        rounds: int | None = None,
        horizon_s: float | None = None,
        world_to_action: bool | None = None,
        action_to_world: bool | None = None,
        rollout_modes: str | None = None,
    ) -> Interaction:
        """The loop's settings: the trained ones ([model.interaction]) with the given parts switched off.

        Raises ``ValueError`` for a setting that would run a part the model was not trained with.
        """
        icfg = self.cfg.interaction
        rounds = icfg.rounds if rounds is None else rounds
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        trained_h = icfg.horizon_s if icfg.uses_predictor else 0.0
        horizon = trained_h if horizon_s is None else horizon_s
        steps = self.cfg.steps_for(horizon)
        if steps > (self.cfg.rollout_steps if icfg.uses_predictor else 0):
            raise ValueError(
                f"a {horizon:g} s rollout exceeds the {trained_h:g} s the model was trained to roll out"
            )
        w2a = icfg.world_to_action if world_to_action is None else world_to_action
        a2w = icfg.action_to_world if action_to_world is None else action_to_world
        for name, asked, trained in (
            ("world -> action", w2a, icfg.world_to_action),
            ("action -> world", a2w, icfg.action_to_world),
        ):
            if asked and not trained:
                raise ValueError(f"the model was trained without {name}; it cannot be switched on")
        modes = rollout_modes or icfg.rollout_modes
        if modes not in ("all", "best"):
            raise ValueError(f"rollout_modes must be 'all' or 'best', got {modes!r}")
        if not icfg.interactive:
            if rounds != 1 or steps == 0:
                raise ValueError(
                    "this model plans once from one action-free rollout (interactive = false): it runs "
                    "exactly one round with a rollout of at most its trained horizon"
                )
        elif rounds > 0 and not icfg.refines:
            raise ValueError(
                "the model was trained as the proposal only (train_rounds = 0): it has no trained "
                f"refinement, so rounds = {rounds} must be 0"
            )
        elif steps == 0:
            rounds = 0  # T_w = 0: no world to refine on, the proposal alone
        return Interaction(rounds, steps, w2a, a2w, modes)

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
        """The interaction loop from context z (B, Nz, D) and condition tokens c (B, Nc, cond_dim).

        prompt: a trajectory (B, H, 3) in metres to refine instead of planning from scratch (needs K >= 1).
        Options left as None take the trained value ([model.interaction]); see ``interaction``.
        """
        s = self.interaction(rounds, horizon_s, world_to_action, action_to_world, rollout_modes)
        shared = Conditions(self.denoiser, c)  # the same for the proposal and every round
        if not self.cfg.interaction.interactive:
            if prompt is not None:
                raise ValueError("a model without interaction has no refinement to take a trajectory prompt")
            z_fut = self.rollout(z, c, None, s.steps)
            state = self.solve(
                shared, self.denoiser.memory(shared, future=z_fut), PROPOSAL, generator=generator
            )
            return self._output([state], [z_fut])
        context = self.denoiser.memory(shared, context=z)
        if prompt is None:
            state = self.solve(shared, context, PROPOSAL, generator=generator)
        else:
            if s.rounds < 1:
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
        passive: Tensor | None = None  # without action -> world every round rolls out the same world
        for k in range(s.rounds):
            memory = context
            if s.world_to_action:  # nothing reads a rollout otherwise
                if s.action_to_world:
                    z_fut = self.rollout(z, c, state, s.steps, s.rollout_modes)
                else:
                    passive = self.rollout(z, c, None, s.steps) if passive is None else passive
                    z_fut = passive
                worlds.append(z_fut)
                memory = self.denoiser.memory(shared, future=z_fut)
            state = self.solve(shared, memory, k, state.trajectory, generator)
            hypotheses.append(state)
        return self._output(hypotheses, worlds)

    def _output(self, hypotheses: list[ActionState], worlds: list[Tensor]) -> PlanOutput:
        modes, logits = self.decode(hypotheses[-1])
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
