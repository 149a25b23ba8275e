"""`dawn-model ablate`: the seed's ablation tables from one trained model (and optionally a 64-token one).

Tables, in the seed's layout, each row scored under the chosen protocol on the same held-out windows
with the same solver noise:
  * interactive rounds K = 0 (proposal only) ... 6;
  * rollout horizon T_w = 0 ... 4 s, with and without interaction ("w/o Int.": the world is rolled
    out from the context alone (action -> world off) and conditions one refinement);
  * world-action coupling: full, w/o world -> action, w/o action -> world;
  * resampler tokens 16 vs 64 (needs a second checkpoint trained with 64 latents).
The latency column is the median time to plan one window from its clip (encoder included), batch 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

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


def headline(protocol: str) -> str:
    return "PDMS" if protocol == "navsim" else "uniad/L2@3s"


def columns(protocol: str) -> tuple[str, ...]:
    return PDMS_COLUMNS if protocol == "navsim" else NUSCENES_COLUMNS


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
        self.metric_options = metric_options or {}  # score's protocol options (nuScenes collision mode)
        self.z, self.c = encode_windows(model, data)

    def run(self, latency: bool = True, **options: Any) -> dict[str, float]:
        plans = plan_windows(self.model, self.z, self.c, seed=self.seed, **options)
        row = dict(
            score(self.protocol, {"m": plans.trajectory}, self.data.scenes, **self.metric_options)["m"]
        )
        if latency:
            row["Lat. (ms)"] = plan_latency_ms(self.model, self.data, self.latency_repeats, **options)
        return row


def run_ablations(
    model: DAWN,
    data: EvalWindows,
    protocol: str,
    rounds: Sequence[int] = range(0, 7),
    horizons: Sequence[float] = (0, 1, 2, 3, 4),
    model_64: DAWN | None = None,
    seed: int = 0,
    progress=None,
    metric_options: dict[str, Any] | None = None,
) -> dict[str, dict[str, dict[str, float]]]:
    """{table name: {row label: {column: value}}}."""
    ab = Ablation(model, data, protocol, seed, metric_options=metric_options)
    tick = progress or (lambda label: None)
    tables: dict[str, dict[str, dict[str, float]]] = {
        "rounds": {},
        "rollout": {},
        "coupling": {},
        "tokens": {},
    }
    for k in rounds:
        tick(f"rounds K={k}")
        tables["rounds"][str(k)] = ab.run(rounds=k)
    max_h = model.cfg.interaction.horizon_s
    for h in horizons:
        if h > max_h + 1e-9 and h > 0:
            continue
        tick(f"rollout T_w={h:g} s")
        row = ab.run(horizon_s=float(h))
        passive = ab.run(latency=False, horizon_s=float(h), rounds=1, action_to_world=False)
        row["w/o Int."] = passive[headline(protocol)]
        tables["rollout"][f"{h:g}s"] = row
    tick("coupling")
    tables["coupling"]["DAWN"] = ab.run()
    tables["coupling"]["w/o World -> Action"] = ab.run(world_to_action=False)
    tables["coupling"]["w/o Action -> World"] = ab.run(action_to_world=False)
    tick("resampler tokens")
    tables["tokens"][str(model.cfg.resampler.num_latents)] = tables["coupling"]["DAWN"]
    if model_64 is not None:
        tables["tokens"][str(model_64.cfg.resampler.num_latents)] = Ablation(
            model_64, data, protocol, seed, metric_options=metric_options
        ).run()
    return tables


def _fmt(value: float | str | None) -> str:
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "-"
    return f"{value:.1f}" if abs(value) >= 10 or value == 0 else f"{value:.3g}"


def markdown_tables(tables: dict[str, dict[str, dict[str, float]]], protocol: str, horizon_a: float) -> str:
    """The tables in the seed's layout."""
    cols = list(columns(protocol))
    head = headline(protocol)
    out = []

    def table(title: str, first: str, rows: dict[str, dict[str, float]], cols: list[str]) -> None:
        if not rows:
            return
        out.append(f"### {title}\n")
        out.append(f"| {first} | " + " | ".join(cols) + " |")
        out.append("|---|" + "---:|" * len(cols))
        for label, row in rows.items():
            out.append(f"| {label} | " + " | ".join(_fmt(row.get(c)) for c in cols) + " |")
        out.append("")

    table(
        "Number of interactive rounds (0 = proposal only)", "# Rounds", tables["rounds"], [*cols, "Lat. (ms)"]
    )
    rollout = {k: {**v, "H_a": f"{horizon_a:g}s"} for k, v in tables["rollout"].items()}
    table("World rollout horizon", "T_w", rollout, ["H_a", head, "w/o Int.", "Lat. (ms)"])
    table("World-action coupling", "Method", tables["coupling"], cols)
    table("Resampler tokens", "# Tokens", tables["tokens"], [*cols, "Lat. (ms)"])
    if len(tables["tokens"]) < 2:
        out.append(
            "(Resampler tokens: pass --checkpoint-64, a model trained with 64 latents, for the second row.)\n"
        )
    return "\n".join(out)
