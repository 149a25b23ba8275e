"""The training loop shared by the four stages.

A stage is a ``Task``: the module to optimise (whose ``forward(**inputs)`` returns a dict of losses with
``total``), a map-style dataset with its collate function, ``inputs`` turning a collated batch into forward
arguments on the device (teacher targets and masks are made there, outside the autograd graph), and
``after_step`` for the EMA teachers. The loop owns everything else: AdamW with the stage schedule, bf16
autocast where the device supports it, gradient clipping, DDP, checkpoints, metrics and resume.

Determinism: the model is built after seeding, the batches of a step depend only on (seed, step, rank) and
every stochastic choice of a step (masks, diffusion noise and timesteps) comes from generators seeded by
(seed, step), never from state carried between steps. A run resumed from the checkpoint after step k
therefore replays steps k+1... exactly as the uninterrupted run computed them.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset as TorchDataset

from dawn_data.errors import DawnDataError
from dawn_data.window_dataset import WindowLoader
from dawn_model.config import PipelineConfig, StageConfig, to_dict
from dawn_model.serialization import load_weights
from dawn_model.train import checkpoint as ckpt
from dawn_model.train.distributed import (
    DistEnv,
    ShardedBatchSampler,
    all_gather_objects,
    all_reduce_mean,
    barrier,
    steps_per_epoch,
)
from dawn_model.train.logging import MetricsLogger
from dawn_model.train.schedule import Schedule, make_optimizer, set_lr

RUN_FILE = "run.json"


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def step_generator(seed: int, step: int, rank: int, stream: int = 0) -> torch.Generator:
    """CPU generator of one step on one rank: the same arguments always give the same draws."""
    mixed = np.random.SeedSequence([seed, step, rank, stream]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(mixed[0]) << 32 | int(mixed[1]))


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """bf16 when asked for and the device runs it natively (CUDA with bf16 support); None: full fp32."""
    if precision == "bf16" and device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return None


@contextlib.contextmanager
def deterministic(device: torch.device, enabled: bool = True):
    """Deterministic kernels for the duration of a run (the previous global setting is restored)."""
    if not enabled:
        yield
        return
    before = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    cudnn = (torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic)
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = False, True
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = cudnn


class Task:
    """One training stage. Subclasses set the attributes below in their constructor."""

    stage: int
    model: nn.Module  # the DAWN model written to model.safetensors
    train_module: nn.Module  # what the optimiser and DDP see: forward(**inputs) -> {"total": ..., ...}
    dataset: TorchDataset
    collate: Callable[[list], Any]
    num_workers: int = 0
    find_unused_parameters: bool = True

    def to(self, device: torch.device) -> None:
        """Move every module of the stage (model, teachers, stage-only modules) to ``device``."""
        self.model.to(device)
        self.train_module.to(device)

    def inputs(self, batch: Any, step: int, env: DistEnv, seed: int) -> dict[str, Any]:
        raise NotImplementedError

    def after_step(self, step: int, momentum: float) -> None:
        """Called after every optimiser step (EMA teachers)."""

    def teacher_state(self) -> dict[str, Tensor]:
        return {}

    def extra_state(self) -> dict[str, Tensor]:
        return {}

    def load_state(self, teacher: dict[str, Tensor], extra: dict[str, Tensor]) -> None:
        """Restore what ``teacher_state`` / ``extra_state`` returned (the loop loads the model weights)."""

    def describe(self) -> dict[str, Any]:
        """Lineage recorded in every checkpoint (inputs, parent checkpoint, cache)."""
        return {}


@dataclass
class LoopOptions:
    run: Path
    resume: bool = False
    max_steps: int | None = None  # stop after this many steps (the schedule still spans the full run)
    checkpoint_every: int | None = None  # steps; default: once per epoch
    keep_checkpoints: int = 2
    tensorboard: bool = True
    deterministic: bool = True
    extra_run_info: dict[str, Any] = field(default_factory=dict)


@dataclass
class LoopResult:
    steps_done: int
    total_steps: int
    final: Path | None
    last_metrics: dict[str, float]
    samples_per_s: float


def _scalars(out: dict[str, Any]) -> dict[str, float]:
    return {
        k: float(v.detach()) for k, v in out.items() if isinstance(v, Tensor) and v.ndim == 0 and k != "total"
    }


# Lineage entries that name where an input was read from, not what it holds: a dataset, cache or checkpoint
# moved to another folder is still the same input, and its fingerprint or sha256 says so.
LOCATION_KEYS = frozenset({"path", "cache", "online"})


def _identity(lineage: Any) -> Any:
    """A task's lineage (``Task.describe``) without its folders: what a resumed run must match."""
    if isinstance(lineage, dict):
        return {k: _identity(v) for k, v in lineage.items() if k not in LOCATION_KEYS}
    return lineage


def _first_difference(old: Any, new: Any, at: str = "") -> tuple[str, Any, Any] | None:
    """(dotted key, old value, new value) of the first entry that differs, None when none does."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new)):
            found = _first_difference(old.get(key), new.get(key), f"{at}.{key}" if at else key)
            if found is not None:
                return found
        return None
    return None if old == new else (at, old, new)


def _check_run(
    run: Path, info: dict[str, Any], resume: bool, lineage: dict[str, Any]
) -> dict[str, Any] | None:
    """Refuse to mix runs: a new run needs an empty folder, a resumed one the same stage, configuration
    and inputs (``lineage``: the dataset's fingerprint, the cache's and the parent checkpoint's sha256)."""
    path = run / RUN_FILE
    if not path.exists():
        if run.exists() and any(run.iterdir()) and not resume:
            raise DawnDataError(run, "exists and is not empty; choose a new --out or pass --resume")
        return None
    old = json.loads(path.read_text(encoding="utf-8"))
    if not resume:
        raise DawnDataError(
            run, "holds a training run already; pass --resume to continue it or choose a new --out"
        )
    for key in ("stage", "pipeline", "world_size", "total_steps", "global_batch"):
        if old.get(key) != info.get(key):
            shown = "" if key == "pipeline" else f" ({old.get(key)!r} then, {info.get(key)!r} now)"
            raise DawnDataError(path, f"cannot resume: {key} differs from the interrupted run{shown}")
    # a run resumed on other data, another cache or another parent would mix two trainings in one set of
    # weights; its checkpoints would name inputs they were only partly trained on
    then = {k: old.get(k) for k in lineage}
    stored = json.loads(json.dumps(lineage))  # as the run file holds it: tuples read back as lists
    found = _first_difference(_identity(then), _identity(stored))
    if found is not None:
        key, was, is_now = found
        raise DawnDataError(
            path,
            f"cannot resume: the inputs differ from the interrupted run's ({key}: {was!r} then, "
            f"{is_now!r} now); choose a new --out",
        )
    return old


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True), encoding="utf-8")
    os.replace(tmp, path)


def run_training(
    task: Task, pipeline: PipelineConfig, stage_cfg: StageConfig, env: DistEnv, opts: LoopOptions
) -> LoopResult:
    """Train ``task`` to the end of its schedule (or ``max_steps``), checkpointing into ``opts.run``."""
    with deterministic(env.device, opts.deterministic):
        return _run_training(task, pipeline, stage_cfg, env, opts)


def _run_training(
    task: Task, pipeline: PipelineConfig, stage_cfg: StageConfig, env: DistEnv, opts: LoopOptions
) -> LoopResult:
    run = Path(opts.run)
    n = len(task.dataset)
    per_epoch = steps_per_epoch(n, stage_cfg.batch_size, env.world_size)
    if per_epoch < 1:
        raise DawnDataError(
            None,
            f"stage {task.stage}: {n} training samples cannot fill one global batch of "
            f"{stage_cfg.batch_size} x {env.world_size} ranks; lower batch_size",
        )
    schedule = Schedule.from_stage(stage_cfg, per_epoch)
    total = schedule.total_steps
    lineage = task.describe()
    info = {
        "stage": task.stage,
        "pipeline": to_dict(pipeline),
        "world_size": env.world_size,
        "total_steps": total,
        "steps_per_epoch": per_epoch,
        "global_batch": stage_cfg.batch_size * env.world_size,
        "samples": n,
        **lineage,
        **opts.extra_run_info,
    }
    old = _check_run(run, info, opts.resume, lineage) if env.is_main else None
    barrier(env)
    if (run / "final" / ckpt.STATE_FILE).exists() and opts.resume:
        return LoopResult(total, total, run / "final", {}, 0.0)

    model, module = task.model, task.train_module
    task.to(env.device)
    optimizer = make_optimizer(module, schedule)
    start = 0
    latest = ckpt.latest_checkpoint(run) if opts.resume else None
    if latest is not None:
        state = ckpt.read_state(latest)
        load_weights(model, latest / ckpt.MODEL_FILE)
        task.load_state(
            ckpt.read_tensors(latest, ckpt.TEACHER_FILE), ckpt.read_tensors(latest, ckpt.EXTRA_FILE)
        )
        opt_state = ckpt.read_optimizer(latest, env.device)
        if opt_state is not None:
            optimizer.load_state_dict(opt_state)
        rng = state.get("rng") or []
        if len(rng) == env.world_size:
            ckpt.set_rng_state(rng[env.rank])
        start = int(state["step"])
    if env.is_main:
        run.mkdir(parents=True, exist_ok=True)
        info["started_utc"] = (old or {}).get("started_utc") or time.strftime(
            "%Y-%m-%dT%H:%M:%SZ", time.gmtime()
        )
        info["autocast"] = str(autocast_dtype(stage_cfg.precision, env.device) or "off")
        _write_json(run / RUN_FILE, info)

    stop = min(total, opts.max_steps) if opts.max_steps is not None else total
    every = opts.checkpoint_every or per_epoch
    if env.distributed:
        ddp_kwargs = {"find_unused_parameters": task.find_unused_parameters}
        if env.device.type == "cuda":
            ddp_kwargs["device_ids"] = [env.device.index]
        wrapped: nn.Module = DistributedDataParallel(module, **ddp_kwargs)
    else:
        wrapped = module
    sampler = ShardedBatchSampler(n, stage_cfg.batch_size, stage_cfg.seed, env, stop, start_step=start)
    loader = WindowLoader(  # forks its workers safely (no decoder state crosses the fork)
        task.dataset,
        batch_sampler=sampler,
        collate_fn=task.collate,
        num_workers=task.num_workers,
        pin_memory=env.device.type == "cuda",
        prefetch_factor=4 if task.num_workers else None,
    )
    amp = autocast_dtype(stage_cfg.precision, env.device)
    params = [p for p in module.parameters() if p.requires_grad]
    logger = MetricsLogger(
        run,
        total_steps=stop,
        start_step=start,
        samples_per_step=stage_cfg.batch_size * env.world_size,
        enabled=env.is_main,
        desc=f"stage {task.stage}",
        tensorboard=opts.tensorboard,
    )
    metrics: dict[str, float] = {}
    rates: list[float] = []
    step = start
    try:
        for step, batch in zip(range(start, stop), loader):
            if step == start:
                logger.restart_clock()  # the first batch includes worker start-up
            lr = schedule.lr(step)
            set_lr(optimizer, lr)
            module.train()
            inputs = task.inputs(batch, step, env, stage_cfg.seed)
            ctx = torch.autocast(env.device.type, dtype=amp) if amp is not None else contextlib.nullcontext()
            with ctx:
                out = wrapped(**inputs)
            loss = out["total"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"stage {task.stage}: loss is {float(loss)} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if stage_cfg.grad_clip > 0:
                grad_norm = torch.nn.utils.clip_grad_norm_(params, stage_cfg.grad_clip)
            else:
                grad_norm = torch.linalg.vector_norm(
                    torch.stack([p.grad.norm() for p in params if p.grad is not None])
                )
            optimizer.step()
            momentum = schedule.momentum(step)
            task.after_step(step, momentum)
            values = {"loss": float(loss.detach()), **_scalars(out), "grad_norm": float(grad_norm)}
            values = all_reduce_mean(values, env)
            record = logger.log(step, {**values, "lr": lr, "momentum": momentum, "epoch": step // per_epoch})
            rates.append(record["samples_per_s"])
            metrics = values
            done = step + 1
            if done % every == 0 or done == stop:
                _save(
                    task,
                    lineage,
                    optimizer,
                    env,
                    run,
                    done,
                    total,
                    per_epoch,
                    ckpt.step_dir(run, done),
                    metrics,
                )
                if env.is_main:
                    ckpt.prune_checkpoints(run, opts.keep_checkpoints)
            step = done
    finally:
        logger.close()
    final = None
    if step >= total:
        final = run / "final"
        latest = ckpt.step_dir(run, total)
        if env.is_main:
            # the last periodic checkpoint is the finished stage; its copy without optimiser is `final`
            tmp = run / ".final.tmp"
            if tmp.exists():
                shutil.rmtree(tmp)
            shutil.copytree(latest, tmp, ignore=shutil.ignore_patterns(ckpt.OPTIMIZER_FILE))
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
        barrier(env)
    steady = rates[1:] if len(rates) > 1 else rates
    return LoopResult(step, total, final, metrics, float(np.median(steady)) if steady else 0.0)


def _save(
    task: Task,
    lineage: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    env: DistEnv,
    run: Path,
    step: int,
    total: int,
    per_epoch: int,
    directory: Path,
    metrics: dict[str, float],
) -> None:
    rng = all_gather_objects(ckpt.rng_state(), env)  # every rank's RNG, restored rank by rank
    if env.is_main:
        state = {
            "stage": task.stage,
            "step": step,
            "epoch": step / per_epoch,
            "total_steps": total,
            "metrics": metrics,
            "rng": rng,
            "lineage": lineage,  # the run's, described once: its inputs do not change while it trains
            "pipeline": json.loads((run / RUN_FILE).read_text(encoding="utf-8"))["pipeline"],
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        ckpt.write_checkpoint(
            directory,
            task.model,
            state,
            teacher=task.teacher_state(),
            extra=task.extra_state(),
            optimizer=optimizer.state_dict(),
        )
    barrier(env)
