"""Trained ablations (``dawn-model ablate --train``): one stage-4 model per row of the seed's tables.

Shared inputs, each trained or built once and reused by every variant (and by a later run):

    SHARED/runs/stage1   SHARED/cache/encoder      stage 1 and its encoder-level cache
    SHARED/runs/stage2   SHARED/cache/resampler    stage 2 and its resampler-level cache
    SHARED/runs/stage3                             stage 3 (the world predictor)
    SHARED/runs/stage2-N SHARED/cache/resampler-N  stage 2 with N resampler latents (the tokens table)

``SHARED`` is the demo's output folder after ``make demo`` (the same layout), or ``OUT/shared``. Then every
variant (``dawn_model.ablate``) trains its own stage 4 into ``OUT/variants/KEY`` from the shared checkpoint
its definition names, with the pipeline's stage-4 schedule (``epochs`` overrides its length, the same for
every variant), and is scored on the same held-out windows with the same solver noise
(``OUT/scores/KEY.json``). Everything is resumable: a finished run or score is kept, an interrupted one
continues. The tables, the controls (constant velocity, ego-status MLP on the same windows) and each
variant's training and scoring time go to ``OUT/ablation.md`` and ``OUT/ablation.json``.

Training-seed noise: with ``train_seeds`` (``--train-seeds 0,1,2``) every variant is trained once per
stage-4 seed (the pipeline's own seed into ``OUT/variants/KEY``, seed S otherwise into
``OUT/variants/KEY-seedS``; the shared stages 1-3 stay one). The tables then hold each metric's mean over
the seeds, and a spread table gives every variant's headline metric per seed, its standard deviation and
its difference from full DAWN trained with the same seed: what a difference between two rows must exceed
before it says more than the seed.
"""

from __future__ import annotations

import hashlib
import json
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_model.ablate import (
    COMPONENTS,
    DEFINITIONS,
    TABLES,
    Variant,
    fill,
    headline,
    markdown_trained,
    trained_tables,
    unique_variants,
)
from dawn_model.config import PipelineConfig, to_dict
from dawn_model.train import checkpoint as ckpt


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _write_json(path: Path, doc: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    tmp.replace(path)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


@dataclass(frozen=True)
class _Run:
    """One trained model: a variant with one stage-4 training seed."""

    variant: Variant
    seed: int


def mean_scores(by_seed: Sequence[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """{variant key: {metric: mean over the seeds}} from one {key: {metric: value}} per seed."""
    first = by_seed[0]
    return {
        key: {m: statistics.fmean(scores[key][m] for scores in by_seed) for m in row}
        for key, row in first.items()
    }


def seed_spread(
    by_seed: dict[int, dict[str, dict[str, float]]],
    variants: dict[str, Variant],
    reference: str | None,
    metric: str,
) -> dict[str, dict[str, Any]]:
    """Per variant: ``metric`` per seed, mean, sample standard deviation and, when full DAWN (key
    ``reference``) is trained too, the per-seed difference from it (same seed) with its mean and sd."""
    out: dict[str, dict[str, Any]] = {}
    seeds = list(by_seed)
    for key in variants:
        values = [by_seed[s][key][metric] for s in seeds]
        row: dict[str, Any] = {
            "per_seed": values,
            "mean": statistics.fmean(values),
            "sd": statistics.stdev(values) if len(values) > 1 else 0.0,
        }
        if reference is not None and key != reference:
            diff = [by_seed[s][key][metric] - by_seed[s][reference][metric] for s in seeds]
            row["vs_dawn"] = diff
            row["vs_dawn_mean"] = statistics.fmean(diff)
            row["vs_dawn_sd"] = statistics.stdev(diff) if len(diff) > 1 else 0.0
        out[key] = row
    return out


def markdown_spread(spread: dict[str, dict[str, Any]], seeds: Sequence[int], metric: str) -> str:
    """The training-seed spread table: one row per variant."""
    head = " | ".join(f"seed {s}" for s in seeds)
    lines = [
        "### Training-seed spread\n",
        f"{metric} of each variant trained with each stage-4 seed; sd: sample standard deviation over the "
        "seeds; vs DAWN: the variant minus full DAWN trained with the same seed (mean +- sd of the paired "
        "differences), the row's direction with the seed held fixed.\n",
        f"| variant | {head} | mean | sd | vs DAWN |",
        "|---|" + "---:|" * (len(seeds) + 3),
    ]
    for key, row in spread.items():
        cells = [f"{v:.1f}" for v in row["per_seed"]] + [f"{row['mean']:.1f}", f"{row['sd']:.1f}"]
        versus = f"{row['vs_dawn_mean']:+.1f} +- {row['vs_dawn_sd']:.1f}" if "vs_dawn" in row else "-"
        lines.append(f"| {key} | " + " | ".join(cells) + f" | {versus} |")
    return "\n".join(lines) + "\n"


class TrainedAblation:
    def __init__(
        self,
        pipeline: PipelineConfig,
        data: str | Path,
        out: str | Path,
        shared: str | Path | None = None,
        epochs: int | None = None,
        tables: Sequence[str] = TABLES,
        rounds: Sequence[int] = range(1, 7),
        horizons: Sequence[float] = (0, 1, 2, 3, 4),
        tokens: Sequence[int] = (16, 64),
        protocol: str = "navsim",
        splits: Sequence[str] = ("val", "test"),
        limit: int | None = None,
        seed: int = 0,
        device: str | None = None,
        jobs: int = 1,
        train_seeds: Sequence[int] | None = None,
    ) -> None:
        self.base, self.data, self.out = pipeline, Path(data), Path(out)
        self.jobs = max(1, jobs)
        self.shared = Path(shared) if shared is not None else self.out / "shared"
        self.epochs, self.protocol, self.splits = epochs, protocol, list(splits)
        self.limit, self.seed, self.device = limit, seed, device
        self.tables = trained_tables(pipeline.model, tables, rounds, horizons, tokens)
        self.variants = unique_variants(self.tables)
        seeds = [pipeline.stage4.seed] if train_seeds is None else list(dict.fromkeys(train_seeds))
        if not seeds:
            raise ValueError("train_seeds is empty: give at least one stage-4 training seed")
        self.train_seeds = seeds
        self.runs = [_Run(v, s) for s in seeds for v in self.variants.values()]
        self.timing: dict[str, dict[str, float]] = {}
        self._ready: dict[str, Path] = {}

    # shared stages --------------------------------------------------------------------------------------
    def run_dir(self, name: str) -> Path:
        return self.shared / "runs" / name

    def cache_dir(self, name: str) -> Path:
        return self.shared / "cache" / name

    def _train(self, stage: int, pipeline: PipelineConfig | Path, out: Path, **kwargs: Any) -> _Clock:
        from dawn_model.train.cli import run_stage

        done = (out / "final" / ckpt.STATE_FILE).exists()
        clock = _Clock()
        run_stage(stage, pipeline, out=out, resume=True, workers=0, device=self.device, **kwargs)
        return _Clock.zero() if done else clock.stop()

    def _cache(self, checkpoint: Path, level: str, out: Path) -> _Clock:
        from dawn_model.train.cache_latents import build_cache

        done = (out / "manifest.json").exists() and (_read_json(out / "manifest.json") or {}).get("complete")
        clock = _Clock()
        build_cache(
            self.data,
            checkpoint,
            level,
            out,
            dtype="fp32",
            device=self.device,
            precision=self.base.stage1.precision,
            progress=True,
        )
        return _Clock.zero() if done else clock.stop()

    def _tokens_pipeline(self, tokens: int) -> PipelineConfig:
        from dawn_model.config import pipeline_from_dict

        raw = to_dict(self.base)
        raw["model"]["resampler"]["num_latents"] = tokens
        raw["model"]["interaction"].update(rounds=0, train_rounds=0)  # the tokens rows are proposal-only
        raw["name"] = f"{self.base.name}-{tokens}tok"
        return pipeline_from_dict(raw)

    def ensure(self, name: str) -> Path:
        """A shared run or cache by its name in ``Variant.parent`` / ``Variant.cache``, made if missing."""
        if name not in self._ready:
            self._ready[name] = self._make(name)
        return self._ready[name]

    def _make(self, name: str) -> Path:
        t = self.timing.setdefault("shared", {})  # name -> {"wall_s", "cpu_s"} of what this run made
        if name == "stage1":
            t[name] = self._train(1, self.base, self.run_dir(name), data=self.data)
            return self.run_dir(name)
        if name == "encoder":
            t[name] = self._cache(self.ensure("stage1"), "encoder", self.cache_dir(name))
            return self.cache_dir(name)
        if name == "stage2":
            t[name] = self._train(2, self.base, self.run_dir(name), cache=self.ensure("encoder"))
            return self.run_dir(name)
        if name == "resampler":
            t[name] = self._cache(self.ensure("stage2"), "resampler", self.cache_dir(name))
            return self.cache_dir(name)
        if name == "stage3":
            t[name] = self._train(3, self.base, self.run_dir(name), cache=self.ensure("resampler"))
            return self.run_dir(name)
        if name.startswith("stage2-"):
            tokens = int(name.split("-")[1])
            pipeline = self._tokens_pipeline(tokens)
            t[name] = self._train(2, pipeline, self.run_dir(name), cache=self.ensure("encoder"))
            return self.run_dir(name)
        if name.startswith("resampler-"):
            tokens = name.split("-")[1]
            t[name] = self._cache(self.ensure(f"stage2-{tokens}"), "resampler", self.cache_dir(name))
            return self.cache_dir(name)
        raise ValueError(f"unknown shared input {name!r}")

    # variants -------------------------------------------------------------------------------------------
    def run_name(self, v: Variant, seed: int | None = None) -> str:
        """The folder (and score) name of variant v trained with stage-4 seed ``seed``: its key for the
        pipeline's own seed, ``KEY-seedS`` for another."""
        return v.key if seed is None or seed == self.base.stage4.seed else f"{v.key}-seed{seed}"

    def variant_dir(self, v: Variant, seed: int | None = None) -> Path:
        return self.out / "variants" / self.run_name(v, seed)

    def _pipeline(self, run: _Run) -> PipelineConfig:
        return run.variant.pipeline(self.base, self.epochs, run.seed)

    def train_variant(self, v: Variant, seed: int | None = None) -> Path:
        parent, cache = self.ensure(v.parent), self.ensure(v.cache)
        out = self.variant_dir(v, seed)
        clock = self._train(4, v.pipeline(self.base, self.epochs, seed), out, cache=cache, init=parent)
        self._record_training(out, clock.wall_s, clock.cpu_s)
        return out

    def _record_training(self, out: Path, wall_s: float, cpu_s: float) -> None:
        record = _read_json(out / "ablation-time.json") or {}
        if wall_s:
            record["train_s"] = record.get("train_s", 0.0) + wall_s
            record["train_cpu_s"] = record.get("train_cpu_s", 0.0) + cpu_s
            _write_json(out / "ablation-time.json", record)

    def train_all(self) -> None:
        """Every variant's stage 4 for every training seed: the shared inputs first (in this process),
        then the runs, ``jobs`` at a time in worker processes (each with its share of the cores),
        costliest first."""
        for v in self.variants.values():
            self.ensure(v.parent), self.ensure(v.cache)
        runs = self.runs
        pending = [r for r in runs if not (self._dir(r) / "final" / ckpt.STATE_FILE).exists()]
        n = len(runs)
        if self.jobs == 1 or len(pending) < 2:
            for i, r in enumerate(runs, 1):
                _log(f"==> ablation variant {i}/{n}: {self._name(r)} ({r.variant.description})")
                self.train_variant(r.variant, r.seed)
            return
        import multiprocessing
        import os
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, (os.cpu_count() or 1) // self.jobs)
        pending.sort(key=lambda r: _cost(r.variant.pipeline(self.base).model), reverse=True)
        _log(f"==> training {len(pending)} of {n} variants, {self.jobs} at a time ({threads} threads each)")
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            self.jobs, mp_context=context, initializer=_quiet_worker, initargs=(threads,)
        ) as pool:
            futures = {}
            for r in pending:
                job = (to_dict(self._pipeline(r)), self._dir(r), self.ensure(r.variant.cache))
                futures[pool.submit(_train_job, *job, self.ensure(r.variant.parent), self.device)] = r
            for done, future in enumerate(as_completed(futures), 1):
                r = futures[future]
                result = future.result()
                if "error" in result:
                    raise DawnDataError(self._dir(r), result["error"])
                self._record_training(self._dir(r), result["wall_s"], result["cpu_s"])
                _log(f"==> variant {done}/{len(pending)} trained: {self._name(r)} ({result['wall_s']:.0f} s)")

    def _name(self, run: _Run) -> str:
        return self.run_name(run.variant, run.seed)

    def _dir(self, run: _Run) -> Path:
        return self.variant_dir(run.variant, run.seed)

    # scoring --------------------------------------------------------------------------------------------
    def _windows(self, model):
        from dawn_model.evaluate import eval_windows

        if not hasattr(self, "_eval"):
            self._eval = eval_windows(Dataset(self.data), model, self.splits, self.limit, with_train=False)
            ids = "\n".join(self._eval.windows["window_id"].to_list())
            self._eval_id = hashlib.sha256(ids.encode()).hexdigest()
        return self._eval

    def score_variant(self, v: Variant, seed: int | None = None) -> dict[str, float]:
        """v's scores (trained with stage-4 seed ``seed``) on the held-out windows, with the solver noise
        of ``self.seed``."""
        from dawn_model.ablate import Ablation
        from dawn_model.evaluate import load_dawn
        from dawn_model.train.loop import seed_everything

        run = self.variant_dir(v, seed)
        sha = ckpt.checkpoint_sha256(ckpt.resolve_checkpoint(run))
        path = self.out / "scores" / f"{self.run_name(v, seed)}.json"
        model, _ = load_dawn(run, self._torch_device())
        windows = self._windows(model)
        old = _read_json(path)
        key = {
            "checkpoint_sha256": sha,
            "windows": self._eval_id,
            "seed": self.seed,
            "protocol": self.protocol,
        }
        if old is not None and all(old.get(k) == val for k, val in key.items()):
            return old["row"]
        clock = _Clock()
        seed_everything(self.seed)
        row = Ablation(model, windows, self.protocol, self.seed).run()
        clock.stop()
        _write_json(path, {**key, "row": row, "eval_s": clock.wall_s, "eval_cpu_s": clock.cpu_s})
        return row

    def controls(self) -> dict[str, dict[str, float]]:
        from dawn_model.evaluate import MLP_SEEDS, baselines, eval_windows, load_dawn, score

        path = self.out / "scores" / "controls.json"
        old = _read_json(path)
        if (
            old is not None
            and old.get("windows") == self._eval_id
            and old.get("seed") == self.seed
            and old.get("mlp_seeds") == MLP_SEEDS
        ):
            return old["rows"]
        model, _ = load_dawn(self._dir(self.runs[0]), self._torch_device())
        data = eval_windows(Dataset(self.data), model, self.splits, self.limit, with_train=True)
        rows = score(self.protocol, baselines(data, self.protocol, seed=self.seed), data.scenes)
        _write_json(path, {"windows": self._eval_id, "seed": self.seed, "mlp_seeds": MLP_SEEDS, "rows": rows})
        return rows

    def _torch_device(self):
        import torch

        return torch.device(self.device or ("cuda" if torch.cuda.is_available() else "cpu"))

    # all ------------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        start, cpu_start = time.perf_counter(), time.process_time()
        n = len(self.runs)
        self.train_all()
        by_seed: dict[int, dict[str, dict[str, float]]] = {s: {} for s in self.train_seeds}
        for i, r in enumerate(self.runs, 1):
            _log(f"==> scoring variant {i}/{n}: {self._name(r)}")
            by_seed[r.seed][r.variant.key] = self.score_variant(r.variant, r.seed)
        controls = self.controls()
        tables = fill(self.tables, mean_scores(list(by_seed.values())), self.protocol)
        doc = {
            "protocol": self.protocol,
            "windows": len(self._eval),
            "stage4_epochs": self.epochs or self.base.stage4.epochs,
            "train_seeds": self.train_seeds,
            "tables": tables,
            "controls": controls,
            "variants": {self._name(r): self._variant_record(r) for r in self.runs},
            "rows": {t: {label: v.key for label, v in rows.items()} for t, rows in self.tables.items()},
            "shared": {
                k: {"wall_s": c.wall_s, "cpu_s": c.cpu_s}
                for k, c in self.timing.get("shared", {}).items()
                if c.wall_s
            },
            "this_run_s": time.perf_counter() - start,
            "this_run_cpu_s": time.process_time() - cpu_start,
        }
        if len(self.train_seeds) > 1:
            head = headline(self.protocol)
            doc["tables_by_seed"] = {
                str(s): fill(self.tables, sc, self.protocol) for s, sc in by_seed.items()
            }
            doc["seed_spread"] = seed_spread(by_seed, self.variants, self._reference(), head)
        self.write(doc)
        return doc

    def _reference(self) -> str | None:
        """The key of full DAWN (the pipeline's K and T_w) when the tables train it: what the spread
        table differences every row from."""
        for table, label in (("coupling", "DAWN"), ("components", COMPONENTS[-1])):
            if label in self.tables.get(table, {}):
                return self.tables[table][label].key
        return None

    def _variant_record(self, r: _Run) -> dict[str, Any]:
        v, run = r.variant, self._dir(r)
        info = _read_json(run / "run.json") or {}
        score = _read_json(self.out / "scores" / f"{self._name(r)}.json") or {}
        return {
            "description": v.description,
            "train_seed": r.seed,
            "overrides": v.overrides,
            "parent": v.parent,
            "cache": v.cache,
            "steps": info.get("total_steps"),
            **{k: (_read_json(run / "ablation-time.json") or {}).get(k) for k in ("train_s", "train_cpu_s")},
            "eval_s": score.get("eval_s"),
            "eval_cpu_s": score.get("eval_cpu_s"),
        }

    def write(self, doc: dict[str, Any]) -> None:
        from dawn_model.visualize import plot_metric_vs_rounds

        cfg = self.base.model
        horizon_a = cfg.trajectory.poses * cfg.trajectory.dt
        head = headline(self.protocol)
        seeds = doc["train_seeds"]
        trained = (
            f"same data, schedule and seed ({seeds[0]})"
            if len(seeds) == 1
            else f"same data and schedule, once per stage-4 training seed ({', '.join(map(str, seeds))}): "
            "every table cell is the mean over the seeds"
        )
        lines = [
            f"# DAWN trained ablations ({self.protocol}, {doc['windows']} held-out windows, "
            f"{doc['stage4_epochs']} stage-4 epochs per variant)\n",
            "Every row is a model trained for it (stage 4 from the shared stage 1-3 checkpoints, "
            f"{trained}), scored on the same windows with the same solver noise. "
            f"Latency: median ms to plan one window from its clip, batch 1. Definitions: {_definitions()}\n",
            markdown_trained(doc["tables"], self.protocol, horizon_a, doc["controls"]),
        ]
        if "seed_spread" in doc:
            lines.append(markdown_spread(doc["seed_spread"], seeds, head))
        lines += [
            "### Variants\n",
            "| variant | definition | stage-4 steps | train s | train CPU s | score s | score CPU s |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        for key, rec in doc["variants"].items():
            cells = [rec["steps"], rec["train_s"], rec["train_cpu_s"], rec["eval_s"], rec["eval_cpu_s"]]
            shown = ["-" if c is None else (f"{c:.0f}" if isinstance(c, float) else str(c)) for c in cells]
            lines.append(f"| {key} | {rec['description']} | " + " | ".join(shown) + " |")
        shared = ", ".join(f"{k} {c['wall_s']:.0f} s" for k, c in doc["shared"].items()) or "all reused"
        minutes = doc["this_run_s"] / 60
        lines.append(f"\nShared stages and caches made in this run: {shared}. This run: {minutes:.1f} min.\n")
        self.out.mkdir(parents=True, exist_ok=True)
        text = "\n".join(lines)
        tmp = self.out / ".ablation.md.tmp"
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(self.out / "ablation.md")
        _write_json(self.out / "ablation.json", doc)
        if len(doc["tables"].get("rounds", {})) > 1:
            plot_metric_vs_rounds(
                doc["tables"]["rounds"], head, self.out / "rounds.png", f"{head} vs rounds (each trained)"
            )


def _cost(cfg) -> float:
    """Relative cost of a variant's training step: denoiser steps plus rollout steps."""
    icfg = cfg.interaction
    if not icfg.uses_predictor:
        return 1.0
    rounds = icfg.train_rounds if icfg.interactive else 1
    return 1.0 + rounds * (1.0 + 0.5 * cfg.rollout_steps)


def _quiet_worker(threads: int) -> None:
    import os
    import threading

    os.environ["TQDM_DISABLE"] = "1"  # the parent reports progress; bars of parallel runs would interleave
    # a pool worker blocks on its queue and outlives a parent that was killed (SIGTERM, SIGKILL): it
    # would go on training into folders a rerun also writes; the variant's checkpoints let a rerun resume
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    import torch

    torch.set_num_threads(threads)


def _exit_with_parent(parent: int, every_s: float = 1.0) -> None:
    import os

    while os.getppid() == parent:
        time.sleep(every_s)
    os._exit(1)


def _train_job(pipeline: dict, out: Path, cache: Path, init: Path, device: str | None) -> dict[str, Any]:
    """Stage 4 of one variant in a worker process: wall and CPU seconds, or the error's message."""
    from dawn_model.config import pipeline_from_dict
    from dawn_model.train.cli import run_stage

    clock = _Clock()
    try:
        run_stage(4, pipeline_from_dict(pipeline), out=out, cache=cache, init=init, resume=True, workers=0,
                  device=device)  # fmt: skip
    except (DawnDataError, ValueError) as e:  # exceptions with custom arguments do not cross processes
        return {"error": str(e)}
    clock.stop()
    return {"wall_s": clock.wall_s, "cpu_s": clock.cpu_s}


class _Clock:
    """Wall and CPU seconds (this process, all its threads) since construction, once stopped."""

    def __init__(self) -> None:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        self.wall_s = self.cpu_s = 0.0

    def stop(self) -> _Clock:
        self.wall_s, self.cpu_s = time.perf_counter() - self._wall, time.process_time() - self._cpu
        return self

    @classmethod
    def zero(cls) -> _Clock:
        return cls()


def _definitions() -> str:
    return "; ".join(f"{name}: {text}" for name, text in DEFINITIONS.items()) + "."
