"""`dawn-model ablate`: the seed's ablation tables, and inference-time switches.

Trained ablations (``--train``, ``dawn_model.train.ablation``): one model per row, each trained in stage 4
from the shared stage 1-3 checkpoints with the same data, schedule and seed, and scored on the same
held-out windows with the same solver noise. Rows that two tables share are one trained model. The
definitions, one per name (the command's help, the report and the README use these):

  components
    backbone only    no resampler: the denoiser reads the dense encoder tokens; the proposal only
    + resampler      the proposal only: a_0 = G(q_prop, c, z); no predictor
    + predictor      one rollout then one plan: z_fut = P(z, c) with no action, then one plan
                     a = G(q, c, z_fut); no proposal a_0 is made or fed anywhere
    + interaction    DAWN: the proposal, then K rounds of z_fut = P(z, c, a_k), a_k+1 = G(q_ref_k, c,
                     z_fut, a_k)
  rounds K = 1..6    DAWN trained with R = K refinement rounds and run with K
  rollout T_w        DAWN with a T_w rollout (column PDMS) and one rollout then one plan with a T_w
                     rollout (column "w/o Int."); T_w = 0 is the proposal only in both columns
  coupling           w/o World -> Action: refinement reads the context z instead of the rolled-out world;
                     w/o Action -> World: the rollout ignores the action hypothesis (one action-free world
                     serves every round)
  resampler tokens   the proposal only with 16 or 64 resampler latents (each token count has its own
                     stage 2); the seed's 16-token row is its proposal-only row (82.8 PDMS, 331 ms in both)

"DAWN" is the pipeline's K and T_w with R = K. Shared rows: + resampler = T_w 0 = tokens 16;
+ predictor = "w/o Int." at the pipeline's T_w; + interaction = rounds K = T_w = coupling "DAWN".

Inference-time switches (``--checkpoint``, ``run_switches``): one model trained with everything on, run
with parts switched off at inference (fewer rounds, a shorter rollout, a coupling direction off). Their
drops mix the value of a part with the shift of running a model other than it was trained; they are
labelled as such and are not the seed's tables.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dawn_model.config import ModelConfig, PipelineConfig, pipeline_from_dict, to_dict
from dawn_model.dawn import DAWN
from dawn_model.evaluate import EvalWindows, encode_windows, plan_latency_ms, plan_windows, score

PDMS_COLUMNS = ("NC", "DAC", "EP", "C", "TTC", "PDMS")  # the seed's column order in its ablation tables
NUSCENES_COLUMNS = (
    "uniad/L2@1s",
    "uniad/L2@2s",
    "uniad/L2@3s",
    "uniad/Col@3s",
    "stp3/L2@avg",
    "stp3/Col@avg",
)
TABLES = ("components", "rounds", "rollout", "coupling", "tokens")
LATENCY = "Lat. (ms)"
W2A, A2W = "w/o World -> Action", "w/o Action -> World"
COMPONENTS = ("backbone only", "+ resampler", "+ predictor", "+ interaction")
DEFINITIONS = {
    "backbone only": "no resampler: the denoiser reads the dense encoder tokens; the proposal only",
    "+ resampler": "the proposal only: a_0 = G(q_prop, c, z); no predictor",
    "+ predictor": "one rollout then one plan: z_fut = P(z, c) with no action, then one plan from it",
    "+ interaction": "DAWN: the proposal, then K rounds of rollout P(z, c, a_k) and refinement",
    "w/o Int.": "one rollout then one plan at that T_w (the + predictor variant)",
    "T_w = 0": "the proposal only (no world to refine on), in both columns",
    W2A: "refinement rounds read the context z instead of the rolled-out world",
    A2W: "the rollout ignores the action hypothesis: one action-free world serves every round",
}


def headline(protocol: str) -> str:
    return "PDMS" if protocol == "navsim" else "uniad/L2@3s"


def columns(protocol: str) -> tuple[str, ...]:
    return PDMS_COLUMNS if protocol == "navsim" else NUSCENES_COLUMNS


# ---------------------------------------------------------------------------------------------- variants
@dataclass(frozen=True)
class Variant:
    """One trained model of the ablation: [model.*] overrides of the pipeline and where it starts."""

    key: str  # folder name; the same key is the same model, whichever table asks for it
    description: str
    overrides: dict[str, dict[str, Any]] = field(hash=False)
    parent: str  # shared checkpoint stage 4 starts from: "stage1", "stage2", "stage3", "stage2-<N>"
    cache: str  # latent cache stage 4 reads: "encoder", "resampler", "resampler-<N>"

    def pipeline(
        self, base: PipelineConfig, epochs: int | None = None, seed: int | None = None
    ) -> PipelineConfig:
        """The base pipeline with this variant's model and, if given, ``epochs`` stage-4 epochs and
        stage-4 training seed ``seed``."""
        raw = to_dict(base)
        for section, values in self.overrides.items():
            raw["model"][section].update(values)
        if epochs is not None:
            raw["stage4"]["epochs"] = epochs
            raw["stage4"]["warmup_epochs"] = min(raw["stage4"]["warmup_epochs"], epochs)
        if seed is not None:
            raw["stage4"]["seed"] = seed
        raw["name"] = f"{base.name}-{self.key}"
        return pipeline_from_dict(raw)


def _s(seconds: float) -> str:
    return f"{seconds:g}s"


def proposal_only(tokens: int | None = None, base_tokens: int | None = None) -> Variant:
    interaction = {"rounds": 0, "train_rounds": 0}
    if tokens is None or tokens == base_tokens:
        return Variant(
            "proposal", DEFINITIONS["+ resampler"], {"interaction": interaction}, "stage2", "resampler"
        )
    return Variant(
        f"proposal-{tokens}tok",
        f"the proposal only with {tokens} resampler latents",
        {"interaction": interaction, "resampler": {"num_latents": tokens}},
        f"stage2-{tokens}",
        f"resampler-{tokens}",
    )


def backbone_only() -> Variant:
    return Variant(
        "backbone",
        DEFINITIONS["backbone only"],
        {"interaction": {"rounds": 0, "train_rounds": 0}, "resampler": {"enabled": False}},
        "stage1",
        "encoder",
    )


def predict_then_plan(horizon_s: float) -> Variant:
    return Variant(
        f"predict-then-plan-T{_s(horizon_s)}",
        f"one rollout of {horizon_s:g} s then one plan (no interaction)",
        {"interaction": {"interactive": False, "rounds": 1, "train_rounds": 1, "horizon_s": horizon_s}},
        "stage3",
        "resampler",
    )


def interactive(rounds: int, horizon_s: float, world_to_action: bool = True, action_to_world: bool = True):
    cut = ("" if world_to_action else "-no-w2a") + ("" if action_to_world else "-no-a2w")
    what = "DAWN" + ("" if world_to_action else ", w/o world -> action")
    what += "" if action_to_world else ", w/o action -> world"
    return Variant(
        f"dawn-K{rounds}-T{_s(horizon_s)}{cut}",
        f"{what}: K = R = {rounds} rounds, {horizon_s:g} s rollout",
        {
            "interaction": {
                "interactive": True,
                "rounds": rounds,
                "train_rounds": rounds,
                "horizon_s": horizon_s,
                "world_to_action": world_to_action,
                "action_to_world": action_to_world,
            }
        },
        "stage3",
        "resampler",
    )


def trained_tables(
    base: ModelConfig,
    tables: Sequence[str] = TABLES,
    rounds: Sequence[int] = range(1, 7),
    horizons: Sequence[float] = (0, 1, 2, 3, 4),
    tokens: Sequence[int] = (16, 64),
) -> dict[str, dict[str, Variant]]:
    """{table: {row label: variant}} in the seed's layout; the rollout table's rows map to a pair
    ``(with interaction, w/o Int.)`` under labels ``"<T_w>"`` and ``"<T_w>/w/o Int."``."""
    icfg = base.interaction
    k, t = icfg.rounds, icfg.horizon_s
    if k < 1 or t <= 0 or not icfg.interactive:
        raise ValueError(
            "the ablations vary a DAWN pipeline: [model.interaction] needs rounds >= 1, horizon_s > 0 "
            "and interactive = true"
        )
    n = base.resampler.num_latents
    dawn = interactive(k, t)
    proposal = proposal_only()
    max_h = base.predictor.target_frames * base.trajectory.dt
    out: dict[str, dict[str, Variant]] = {}
    for table in tables:
        if table == "components":
            rows = [backbone_only(), proposal, predict_then_plan(t), dawn]
            out[table] = dict(zip(COMPONENTS, rows))
        elif table == "rounds":
            out[table] = {str(r): interactive(r, t) for r in rounds}
        elif table == "rollout":
            rows = {}
            for h in horizons:
                if h > max_h + 1e-9:
                    continue
                base.steps_for(h)  # a horizon off the frame grid is refused here
                with_int = proposal if h == 0 else interactive(k, float(h))
                without = proposal if h == 0 else predict_then_plan(float(h))
                rows[_s(h)], rows[f"{_s(h)}/w/o Int."] = with_int, without
            out[table] = rows
        elif table == "coupling":
            out[table] = {
                "DAWN": dawn,
                W2A: interactive(k, t, False, True),
                A2W: interactive(k, t, True, False),
            }
        elif table == "tokens":
            out[table] = {str(m): proposal_only(m, n) for m in tokens}
        else:
            raise ValueError(f"unknown ablation table {table!r} (tables: {', '.join(TABLES)})")
    return out


def unique_variants(tables: dict[str, dict[str, Variant]]) -> dict[str, Variant]:
    """Each model once, in first-seen order."""
    out: dict[str, Variant] = {}
    for rows in tables.values():
        for v in rows.values():
            out.setdefault(v.key, v)
    return out


def fill(tables: dict[str, dict[str, Variant]], scores: dict[str, dict[str, float]], protocol: str):
    """{table: {row: {column: value}}} from each variant's scores; the rollout table gets its
    "w/o Int." column from the paired rows."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    head = headline(protocol)
    for table, rows in tables.items():
        if table == "rollout":
            filled = {}
            for label, v in rows.items():
                if label.endswith("/w/o Int."):
                    continue
                row = dict(scores[v.key])
                row["w/o Int."] = scores[rows[f"{label}/w/o Int."].key][head]
                filled[label] = row
            out[table] = filled
        else:
            out[table] = {label: dict(scores[v.key]) for label, v in rows.items()}
    return out


# ------------------------------------------------------------------------------- inference-time switches
class Ablation:
    """Scores interaction settings of one model on one set of windows, encoding each window once."""

    def __init__(
        self,
        model: DAWN,
        data: EvalWindows,
        protocol: str,
        seed: int = 0,
        latency_repeats: int = 3,
        metric_options: dict[str, Any] | None = None,
    ):
        self.model, self.data, self.protocol, self.seed = model, data, protocol, seed
        self.latency_repeats = latency_repeats
        self.metric_options = metric_options or {}  # nuScenes: collision mode, partial-future convention
        self.z, self.c = encode_windows(model, data)

    def run(self, latency: bool = True, **options: Any) -> dict[str, float]:
        plans = plan_windows(self.model, self.z, self.c, seed=self.seed, **options)
        row = dict(
            score(self.protocol, {"m": plans.trajectory}, self.data.scenes, **self.metric_options)["m"]
        )
        if latency:
            row[LATENCY] = plan_latency_ms(self.model, self.data, self.latency_repeats, **options)
        return row


def run_switches(
    model: DAWN,
    data: EvalWindows,
    protocol: str,
    rounds: Sequence[int] = range(0, 7),
    horizons: Sequence[float] = (0, 1, 2, 3, 4),
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    metric_options: dict[str, Any] | None = None,
) -> dict[str, dict[str, dict[str, float]]]:
    """Inference-time switches of one trained model: {table: {row: {column: value}}}.

    Rounds K (beyond the trained R each extra round repeats the last trained refinement), rollout
    horizons up to the trained one (0 = the proposal only), and each coupling direction switched off.
    """
    icfg = model.cfg.interaction
    if not icfg.refines:
        raise ValueError("inference-time switches need a model trained with refinement rounds")
    ab = Ablation(model, data, protocol, seed, metric_options=metric_options)
    tick = progress or (lambda label: None)
    tables: dict[str, dict[str, dict[str, float]]] = {"rounds": {}, "rollout": {}, "coupling": {}}
    for k in rounds:
        tick(f"rounds K={k}")
        tables["rounds"][str(k)] = ab.run(rounds=k)
    for h in horizons:
        if h > icfg.horizon_s + 1e-9:
            continue
        tick(f"rollout T_w={h:g} s")
        tables["rollout"][_s(h)] = ab.run(horizon_s=float(h))
    tick("coupling")
    tables["coupling"]["DAWN"] = ab.run()
    tables["coupling"][W2A] = ab.run(world_to_action=False)
    tables["coupling"][A2W] = ab.run(action_to_world=False)
    return tables


# ----------------------------------------------------------------------------------------------- reports
def _fmt(value: float | str | None) -> str:
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "-"
    return f"{value:.1f}" if abs(value) >= 10 or value == 0 else f"{value:.3g}"


class _Markdown:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def table(self, title: str, first: str, rows: dict[str, dict[str, Any]], cols: Sequence[str]) -> None:
        if not rows:
            return
        self.lines += [f"### {title}\n", f"| {first} | " + " | ".join(cols) + " |"]
        self.lines.append("|---|" + "---:|" * len(cols))
        for label, row in rows.items():
            self.lines.append(f"| {label} | " + " | ".join(_fmt(row.get(c)) for c in cols) + " |")
        self.lines.append("")

    def text(self) -> str:
        return "\n".join(self.lines)


def markdown_trained(
    tables: dict[str, dict[str, dict[str, float]]],
    protocol: str,
    horizon_a: float,
    controls: dict[str, dict[str, float]] | None = None,
) -> str:
    """The trained ablation tables in the seed's layout, controls beside them."""
    cols, head = list(columns(protocol)), headline(protocol)
    md = _Markdown()
    if "components" in tables:
        marks = {
            "backbone only": ("", "", ""),
            "+ resampler": ("x", "", ""),
            "+ predictor": ("x", "x", ""),
            "+ interaction": ("x", "x", "x"),
        }
        rows = {
            label: dict(zip(("Res.", "Pred.", "Inter."), marks[label])) | row
            for label, row in tables["components"].items()
        }
        md.table("Components (trained)", "Row", rows, ["Res.", "Pred.", "Inter.", *cols])
    md.table("Interactive rounds (trained, R = K)", "# Rounds", tables.get("rounds", {}), [*cols, LATENCY])
    rollout = {k: {**v, "H_a": _s(horizon_a)} for k, v in tables.get("rollout", {}).items()}
    md.table("World rollout horizon (trained)", "T_w", rollout, ["H_a", head, "w/o Int.", LATENCY])
    md.table("World-action coupling (trained)", "Method", tables.get("coupling", {}), cols)
    md.table(
        "Resampler tokens (trained, proposal only)", "# Tokens", tables.get("tokens", {}), [*cols, LATENCY]
    )
    if controls:
        md.table("Controls on the same windows", "Method", controls, cols)
    return md.text()


def markdown_switches(
    tables: dict[str, dict[str, dict[str, float]]], protocol: str, trained_rounds: int
) -> str:
    """The inference-time switch tables, labelled as such."""
    cols, head = list(columns(protocol)), headline(protocol)
    md = _Markdown()
    md.lines.append(
        "Inference-time switches of one model trained with everything on (not the seed's trained "
        f"ablations). The model trained R = {trained_rounds} refinement rounds; a round K > R repeats the "
        "last trained refinement.\n"
    )
    md.table("Rounds K at inference (0 = proposal only)", "# Rounds", tables["rounds"], [*cols, LATENCY])
    md.table("Rollout horizon at inference (0 = proposal only)", "T_w", tables["rollout"], [head, LATENCY])
    md.table("Coupling direction switched off at inference", "Method", tables["coupling"], cols)
    return md.text()
