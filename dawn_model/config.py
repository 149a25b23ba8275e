"""Typed configuration of a DAWN pipeline, loaded from ``pipelines/*.toml``.

A pipeline file has a ``[data]`` table, one ``[model.*]`` table per module and one ``[stageN]`` table per
training stage. Every table maps onto a dataclass below; unknown keys and wrong types are refused with the
offending key named. Keys that describe the data (clip length, image size, number of poses, pose interval)
live only in ``[data]``: the module tables inherit them, and if a module table repeats one it must agree.
Where the seed paper states a value, the default is that value (its NAVSIM configuration), so a missing key
means "as in the paper"; where the paper is silent, the default is this toolkit's choice. The paper
pipelines tag every key with which of the two it is (``tests/model/test_config.py`` checks the tags).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dawn_data.ego_status import EGO_STATUS_COLUMNS
from dawn_data.errors import DawnDataError
from dawn_model.modules.encoder import EncoderConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


@dataclass
class DataConfig:
    history: int = 4  # context frames at `fps`; the last one is the anchor (current) frame
    future: int = 12  # future frames of a window: world-model targets at `fps`
    fps: float = 2.0
    width: int = 512
    height: int = 256
    poses: int = 8  # future ego poses of the planning target, one every 1/fps s (8 = 4 s at 2 Hz)

    def __post_init__(self) -> None:
        _positive(self, "history", "future", "fps", "width", "height", "poses")
        if self.poses > self.future:
            raise ValueError(f"poses = {self.poses} exceeds future = {self.future} frames")


@dataclass
class ResamplerConfig:
    num_latents: int = 16  # the token bottleneck (the paper's ablation: 16 or 64)
    dim: int = 1024  # width of the resampler's own blocks
    heads: int = 16
    encoder_layers: int = 4
    decoder_layers: int = 2
    mlp_ratio: float = 4.0
    latent_dim: int = 1024  # width of the latent tokens z handed to the predictor and denoiser
    aux_planner: bool = True  # the stage-2 auxiliary diffusion planner head (same config as the denoiser)
    # whether that planner reads the ego status beside z and the command; False hands it the status as
    # unknown, so the trajectory it is trained on can only come from the image, through z
    aux_ego_status: bool = True
    # False: no resampler; the planner reads the dense encoder tokens and makes the proposal only (the
    # seed's "backbone only" ablation row; rolling the world out over every dense token is not offered)
    enabled: bool = True

    def __post_init__(self) -> None:
        _positive(self, "num_latents", "dim", "heads", "encoder_layers", "decoder_layers", "latent_dim")
        _positive(self, "mlp_ratio")
        _divisible(self, "dim", "heads")


@dataclass
class PredictorConfig:
    dim: int = 384
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    rope_base: float = 10000.0
    checkpointing: bool = True  # activation checkpointing per block while training
    target_frames: int = 12  # future latent states supervised in stage 3 (inherited from [data] future)

    def __post_init__(self) -> None:
        _positive(self, "dim", "depth", "heads", "mlp_ratio", "rope_base", "target_frames")
        _divisible(self, "dim", "heads")
        if (self.dim // self.heads) % 2:
            raise ValueError(f"head dim {self.dim // self.heads} must be even for RoPE")


@dataclass
class DenoiserConfig:
    dim: int = 384
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    modes: int = 6  # trajectory hypotheses denoised jointly
    # mode anchors: each mode starts its solve from its own anchor trajectory (k-means centres of the
    # training futures, noised to the diffusion's truncation) and is trained towards the ground truth when
    # its anchor is the nearest; False: every mode starts from pure noise and is assigned winner-take-all
    anchors: bool = False
    # where a refinement solve starts: the anchors (like the proposal) or the previous hypothesis a_k noised
    # to the truncation, so that each round corrects the last one (meant for truncated diffusion)
    refine_start: Literal["anchors", "hypothesis"] = "anchors"

    def __post_init__(self) -> None:
        _positive(self, "dim", "depth", "heads", "mlp_ratio", "modes")
        _divisible(self, "dim", "heads")


@dataclass
class DiffusionConfig:
    train_timesteps: int = 1000
    beta_schedule: Literal["linear", "scaled_linear", "squaredcos_cap_v2"] = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    sample_steps: int = 5  # DPM-Solver++ steps per denoiser solve
    # steps of a refinement solve that starts from the previous hypothesis ([model.denoiser] refine_start
    # = "hypothesis"): it starts close to its answer, so it may need fewer; 0 means sample_steps
    refine_steps: int = 0
    solver_order: Literal[1, 2] = 2
    timestep_spacing: Literal["linspace", "leading", "trailing"] = "linspace"
    # fraction of the schedule in use: training noises to timesteps below truncation * train_timesteps and
    # sampling starts there (truncated diffusion from mode anchors); 1.0 is the whole schedule
    truncation: float = 1.0

    @property
    def active_timesteps(self) -> int:
        return max(1, round(self.truncation * self.train_timesteps))

    def __post_init__(self) -> None:
        _positive(self, "train_timesteps", "sample_steps", "beta_start", "beta_end")
        if not 0 < self.truncation <= 1:
            raise ValueError(f"truncation = {self.truncation} must lie in (0, 1]")
        for key in ("sample_steps", "refine_steps"):
            if getattr(self, key) > self.active_timesteps:
                raise ValueError(
                    f"{key} = {getattr(self, key)} exceeds the {self.active_timesteps} timesteps in use"
                )
        if self.refine_steps < 0:
            raise ValueError(f"refine_steps = {self.refine_steps} must be >= 0 (0: sample_steps)")

    @property
    def refinement_steps(self) -> int:
        """Solver steps of a refinement that starts from the previous hypothesis."""
        return self.refine_steps or self.sample_steps


@dataclass
class ConditioningConfig:
    # ego-status features in this order, named as the unified frame columns; NaN marks a missing value
    ego_features: list[str] = field(default_factory=lambda: list(EGO_STATUS_COLUMNS))
    ego_scale: list[float] = field(default_factory=lambda: [10.0, 2.0, 3.0, 3.0, 0.5])  # typical magnitudes
    commands: int = 4  # driving commands: 0 left, 1 straight, 2 right, 3 unknown
    # past ego poses (x, y, yaw in the current frame) before the current one, oldest first, appended to the
    # ego status: NAVSIM's agent input carries them, and the ego-status MLP baseline sees them too
    history_poses: int = 0
    history_scale: list[float] = field(default_factory=lambda: [10.0, 1.0, 0.2])  # x, y, yaw magnitudes

    @property
    def num_inputs(self) -> int:
        """Length of the ego-status vector: the features, then 3 values per history pose."""
        return len(self.ego_features) + 3 * self.history_poses

    @property
    def input_scale(self) -> list[float]:
        return [*self.ego_scale, *(self.history_scale * self.history_poses)]

    def __post_init__(self) -> None:
        if not self.ego_features:
            raise ValueError("ego_features must name at least one feature")
        if len(self.ego_scale) != len(self.ego_features):
            raise ValueError(
                f"ego_scale has {len(self.ego_scale)} entries for {len(self.ego_features)} ego_features"
            )
        if any(s <= 0 for s in self.ego_scale):
            raise ValueError("ego_scale entries must be positive")
        _positive(self, "commands")
        if self.history_poses < 0:
            raise ValueError(f"history_poses must be >= 0, got {self.history_poses}")
        if len(self.history_scale) != 3 or any(s <= 0 for s in self.history_scale):
            raise ValueError("history_scale must be three positive magnitudes (x, y, yaw)")


@dataclass
class InteractionConfig:
    """How world and action interact, at inference (``rounds``...) and in the stage-4 training forward.

    The model is trained as configured here; inference may switch parts off (fewer rounds, a shorter
    rollout, a coupling direction removed) but never on (see ``DAWN.interact``).
    """

    rounds: int = 4  # K: refinement rounds at inference (0 = the proposal only)
    horizon_s: float = 4.0  # T_w: latent rollout horizon in seconds (0 = no rollout: the proposal only)
    world_to_action: bool = True  # refinement reads the rolled-out world (False: the context z instead)
    action_to_world: bool = True  # the rollout is conditioned on the action hypothesis (False: on nothing)
    # False: "one rollout then one plan" (the seed's "w/o Int."): the world is rolled out once from the
    # context without any action, and one plan is denoised from that rollout; there is no proposal a_0
    # and no refinement. Needs rounds = train_rounds = 1 (the one plan) and horizon_s > 0.
    interactive: bool = True
    rollout_modes: Literal["all", "best"] = "all"  # roll out one world per mode, or only for the top mode
    # R: refinement rounds of the stage-4 training forward; round r trains refinement query q_ref[r].
    # Inference rounds k >= R reuse the last trained query q_ref[R-1] (the round R-1 refinement, repeated).
    train_rounds: int = 4
    # how stage 4 forms the hypothesis a_r handed to the next round: "solver", a full no-grad solve as at
    # inference (the seed's Algorithm: a_r is the denoiser's output); "one_step", the detached prediction
    # of the training step itself (cheaper, not in the paper)
    train_hypotheses: Literal["one_step", "solver"] = "solver"

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.train_rounds < 0:
            raise ValueError("rounds and train_rounds must be >= 0")
        if self.horizon_s < 0:
            raise ValueError(f"horizon_s = {self.horizon_s} must be >= 0")
        if not self.interactive:
            if self.rounds != 1 or self.train_rounds != 1:
                raise ValueError(
                    "interactive = false is one rollout then one plan: set rounds = 1 and train_rounds = 1"
                )
            if self.horizon_s == 0:
                raise ValueError(
                    "interactive = false plans from a rollout, so horizon_s must be > 0 "
                    "(with no rollout the model is the proposal only: rounds = train_rounds = 0)"
                )
            if not (self.world_to_action and self.action_to_world):
                raise ValueError("world_to_action / action_to_world are switches of the interactive loop")
        elif self.horizon_s == 0 and self.train_rounds > 0:
            raise ValueError(
                "horizon_s = 0 (no rollout) is the proposal only: set train_rounds = 0 and rounds = 0"
            )

    @property
    def refines(self) -> bool:
        """Whether the model is trained with refinement rounds (and so may run them at inference)."""
        return self.interactive and self.train_rounds > 0 and self.horizon_s > 0

    @property
    def uses_predictor(self) -> bool:
        """Whether any trained path rolls the world out (else the predictor is not part of the model)."""
        return not self.interactive or self.refines


@dataclass
class TrajectoryConfig:
    poses: int = 8  # inherited from [data] poses
    dt: float = 0.5  # seconds between poses, inherited from 1 / [data] fps
    # initial normalisation (x, y, yaw); DAWN.normalizer.fit() replaces it with per-pose data statistics
    mean: list[float] = field(default_factory=lambda: [10.0, 0.0, 0.0])
    std: list[float] = field(default_factory=lambda: [10.0, 3.0, 0.3])

    def __post_init__(self) -> None:
        _positive(self, "poses", "dt")
        if len(self.mean) != 3 or len(self.std) != 3:
            raise ValueError("mean and std need three entries (x, y, yaw)")
        if any(s <= 0 for s in self.std):
            raise ValueError("std entries must be positive")


@dataclass
class LossConfig:
    classification: float = 1.0
    regression: float = 1.0
    velocity: float = 0.5
    yaw: float = 0.5
    # the regression term's units: "metres" (the far poses, whose errors are largest, dominate it) or
    # "normaliser": each pose's x / y error over the trajectory normaliser's per-pose std, so a near pose
    # weighs as much as a far one, as the ego-status MLP's standardised outputs do (not in the seed)
    regression_units: Literal["metres", "normaliser"] = "metres"
    world: float = 1.0
    world_distance: Literal["l1", "mse", "smooth_l1"] = "l1"
    reconstruction: float = 1.0
    reconstruction_distance: Literal["l1", "mse", "smooth_l1"] = "mse"
    aux_planning: float = 1.0  # weight of the stage-2 auxiliary planner loss

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and value < 0:
                raise ValueError(f"loss weight {f.name} = {value} must be >= 0")


@dataclass
class ModelConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    resampler: ResamplerConfig = field(default_factory=ResamplerConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    conditioning: ConditioningConfig = field(default_factory=ConditioningConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        steps = self.interaction.horizon_s / self.trajectory.dt
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"interaction.horizon_s = {self.interaction.horizon_s} is not a multiple of the "
                f"{self.trajectory.dt} s frame interval"
            )
        if round(steps) > self.predictor.target_frames:
            raise ValueError(
                f"interaction.horizon_s = {self.interaction.horizon_s} needs {round(steps)} future states, "
                f"more than predictor.target_frames = {self.predictor.target_frames}"
            )
        if not self.resampler.enabled and self.interaction.uses_predictor:
            raise ValueError(
                "without the resampler ([model.resampler] enabled = false) the planner reads the dense "
                "encoder tokens and makes the proposal only: set [model.interaction] rounds = 0 and "
                "train_rounds = 0"
            )
        if not self.interaction.uses_predictor and self.interaction.rounds > 0:
            raise ValueError(
                "a model trained without refinement (train_rounds = 0 or horizon_s = 0) has only its "
                f"proposal: rounds = {self.interaction.rounds} must be 0"
            )
        if self.diffusion.refinement_steps != self.diffusion.sample_steps and (
            self.denoiser.refine_start != "hypothesis"
        ):
            raise ValueError(
                "diffusion.refine_steps applies to refinements that start from the previous hypothesis; "
                'with denoiser.refine_start = "anchors" every solve takes sample_steps'
            )
        if self.conditioning.history_poses >= self.encoder.frames:
            raise ValueError(
                f"conditioning.history_poses = {self.conditioning.history_poses} must be below the "
                f"{self.encoder.frames} context frames (the last one is the current pose)"
            )

    @property
    def rollout_steps(self) -> int:
        """Future latent states rolled out at the configured horizon T_w."""
        return round(self.interaction.horizon_s / self.trajectory.dt)

    @property
    def context_shape(self) -> tuple[int, int]:
        """(tokens, width) of the context the planner reads: resampler latents z, or the dense encoder
        tokens when there is no resampler."""
        if self.resampler.enabled:
            return self.resampler.num_latents, self.resampler.latent_dim
        return self.encoder.num_tokens, self.encoder.dim

    def steps_for(self, horizon_s: float) -> int:
        """Future latent states for a rollout horizon in seconds (validated like ``horizon_s``)."""
        steps = horizon_s / self.trajectory.dt
        if horizon_s < 0 or abs(steps - round(steps)) > 1e-6 or round(steps) > self.predictor.target_frames:
            raise ValueError(
                f"rollout horizon {horizon_s} s must be a multiple of {self.trajectory.dt} s "
                f"between 0 and {self.predictor.target_frames * self.trajectory.dt} s"
            )
        return round(steps)


@dataclass
class StageConfig:
    epochs: int = 150
    batch_size: int = 16  # per device
    lr: float = 1e-4  # peak learning rate, reached after the warm-up
    lr_start: float = 5e-5  # learning rate at the first step of the warm-up
    lr_final: float = 1e-6  # end of the cosine decay
    warmup_epochs: float = 8.0
    weight_decay: float = 0.04
    ema_start: float = 0.996  # EMA momentum of the teacher, increased linearly ...
    ema_end: float = 0.999  # ... to this value over training
    grad_clip: float = 1.0  # max gradient norm; 0 disables clipping
    precision: Literal["bf16", "fp32"] = "bf16"  # bf16 autocast where the device supports it
    seed: int = 0

    def __post_init__(self) -> None:
        _positive(self, "epochs", "batch_size", "lr")
        if not 0 <= self.warmup_epochs <= self.epochs:
            raise ValueError(f"warmup_epochs = {self.warmup_epochs} must lie in [0, epochs]")
        if self.lr_start < 0 or self.lr_final < 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("lr_start, lr_final, weight_decay and grad_clip must be >= 0")
        if not (0 <= self.ema_start <= 1 and 0 <= self.ema_end <= 1):
            raise ValueError("ema_start and ema_end must lie in [0, 1]")


@dataclass
class Stage1Config(StageConfig):
    # weight of stage 1's pixel term (``dawn_model.train.stage1``: a decoder reconstructs every token's
    # pixels from the student's tokens of the whole clip); 0 is the seed's V-JEPA objective alone
    pixel_weight: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.pixel_weight < 0:
            raise ValueError(f"pixel_weight = {self.pixel_weight} must be >= 0")


@dataclass
class PipelineConfig:
    name: str = "dawn"
    description: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: StageConfig = field(default_factory=StageConfig)
    stage3: StageConfig = field(default_factory=StageConfig)
    stage4: StageConfig = field(default_factory=StageConfig)

    def stage(self, n: int) -> StageConfig:
        if n not in (1, 2, 3, 4):
            raise ValueError(f"there is no training stage {n}")
        return getattr(self, f"stage{n}")


# keys of module tables that are facts about the data: (table, key) -> function of DataConfig
_DERIVED: dict[tuple[str, str], typing.Callable[[DataConfig], Any]] = {
    ("encoder", "frames"): lambda d: d.history,
    ("encoder", "img_height"): lambda d: d.height,
    ("encoder", "img_width"): lambda d: d.width,
    ("trajectory", "poses"): lambda d: d.poses,
    ("trajectory", "dt"): lambda d: 1.0 / d.fps,
    ("predictor", "target_frames"): lambda d: d.future,
}


def load_pipeline(path: str | Path) -> PipelineConfig:
    """Read and validate a pipeline TOML file (or a shipped one by name, e.g. ``paper_navsim``); any problem
    raises ``DawnDataError(path, ...)``."""
    from dawn_model.pipeline_files import resolve_pipeline

    path = resolve_pipeline(path)
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise DawnDataError(path, "pipeline file does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise DawnDataError(path, f"not valid TOML: {e}") from None
    return pipeline_from_dict(raw, path)


def pipeline_from_dict(raw: dict[str, Any], path: str | Path | None = None) -> PipelineConfig:
    """Build a ``PipelineConfig`` from the parsed tables of a pipeline file."""
    raw = dict(raw)
    data = _build(DataConfig, raw.pop("data", {}), "data", path)
    model_table = raw.pop("model", {})
    if not isinstance(model_table, dict):
        raise DawnDataError(path, "[model] must be a table")
    model_table = _with_derived(model_table, data, path)
    model = _build(ModelConfig, model_table, "model", path)
    top = _build(PipelineConfig, raw, "", path, skip={"data", "model"})
    return dataclasses.replace(top, data=data, model=model)


def model_from_dict(raw: dict[str, Any]) -> ModelConfig:
    """Inverse of ``to_dict`` for a ``ModelConfig`` (as stored beside model weights)."""
    return _build(ModelConfig, raw, "model", None)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (JSON / TOML serialisable)."""
    return dataclasses.asdict(cfg)


def _with_derived(model_table: dict[str, Any], data: DataConfig, path: str | Path | None) -> dict[str, Any]:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in model_table.items()}
    for (table, key), derive in _DERIVED.items():
        section = out.setdefault(table, {})
        if not isinstance(section, dict):
            continue  # _build reports the wrong type
        value = derive(data)
        if key in section:
            given = section[key]
            same = isinstance(given, (int, float)) and not isinstance(given, bool)
            same = same and math.isclose(float(given), float(value), rel_tol=1e-9)
            if not same:
                raise DawnDataError(
                    path,
                    f"[model.{table}] {key} = {given!r} disagrees with [data] (which gives {value!r}); "
                    "leave it out, it is taken from [data]",
                )
        section[key] = value
    return out


def _build(cls: type, table: Any, section: str, path: str | Path | None, skip: set[str] | None = None) -> Any:
    where = f"[{section}]" if section else "top level"
    if not isinstance(table, dict):
        raise DawnDataError(path, f"{where} must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in (skip or set())]
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key not in names:
            raise DawnDataError(path, f"{where} unknown key '{key}' (known: {', '.join(names)})")
        sub = f"{section}.{key}" if section else key
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = _build(hint, value, sub, path)
        else:
            kwargs[key] = _coerce(value, hint, sub, path)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise DawnDataError(path, f"{where} {e}") from None


def _coerce(value: Any, hint: Any, key: str, path: str | Path | None) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)

    def bad(expected: str) -> DawnDataError:
        return DawnDataError(path, f"{key}: expected {expected}, got {type(value).__name__} {value!r}")

    if origin is Literal:
        if value not in args or type(value) is not type(args[args.index(value)]):
            raise DawnDataError(path, f"{key}: expected one of {list(args)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key, path)
    if origin is list:
        if not isinstance(value, list):
            raise bad(f"a list of {getattr(args[0], '__name__', args[0])}")
        return [_coerce(v, args[0], f"{key}[{i}]", path) for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    raise DawnDataError(path, f"{key}: unsupported configuration type {hint!r}")


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ValueError(f"{name} = {value} must be positive")


def _divisible(obj: Any, a: str, b: str) -> None:
    if getattr(obj, a) % getattr(obj, b):
        raise ValueError(f"{a} = {getattr(obj, a)} is not a multiple of {b} = {getattr(obj, b)}")
