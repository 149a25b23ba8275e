"""Latency of each DAWN component and of each interactive round (``dawn-model bench``).

Each measurement is the median over ``repeats`` runs after ``warmup`` runs, with the device synchronised
around every run. Inputs are random tensors of the configured shapes: latency does not depend on their
values. Components are timed on the same inputs the interaction loop would give them. The plan is timed
end to end with the configured K rounds and with K = 0 (the proposal alone), alternating run by run so
that a busy moment of the machine hits both, and ``interaction_ratio`` gives what the rounds cost.

Each plan row also carries its arithmetic: the floating-point operations of its matrix products,
convolutions and attention (``plan_mflops``, counted by ``torch.utils.flop_counter``). The quotient of
the two plans' counts is the floor of ``interaction_ratio`` on a machine that ran every operation at the
same rate per FLOP; where the measured ratio is above it, the rounds' small operations run slower per
FLOP than the proposal's (``format_table`` prints both rates).
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from dawn_model.dawn import DAWN, ActionState
from dawn_model.modules.denoiser import PROPOSAL, Conditions


@dataclass
class Timing:
    name: str
    median_ms: float
    min_ms: float
    runs: int
    rounds: int | None = None  # K of an end-to-end plan row; None for every other row
    mflops: float | None = None  # arithmetic of one call (plan rows), see ``plan_mflops``


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: torch.device) -> dict[str, str]:
    info = {
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "threads": str(torch.get_num_threads()),
        "device": str(device),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(fn: Callable[[], object], device: torch.device, repeats: int, warmup: int) -> list[float]:
    """Wall-clock milliseconds of ``repeats`` calls of fn after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def _timing(name: str, times: list[float], rounds: int | None = None) -> Timing:
    return Timing(name, statistics.median(times), min(times), len(times), rounds)


def _cpu_attention_flops(query, key, value, *args, out_shape=None, **kwargs) -> int:
    # the counter knows the CUDA attention kernels; on the CPU the fused kernel is this one
    return sdpa_flop_count(query, key, value)


_CPU_ATTENTION = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention_flops}


def plan_mflops(model: DAWN, plan: Callable[[], object]) -> float:
    """Millions of floating-point operations of one ``plan()`` call: matrix products, convolutions and
    attention, the arithmetic that grows with the model (elementwise work is not counted)."""
    grads = [p.requires_grad for p in model.parameters()]
    model.requires_grad_(False)  # the counter's module tracker needs tensors without autograd history
    try:
        with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=_CPU_ATTENTION) as counter:
            plan()
    finally:
        for p, g in zip(model.parameters(), grads, strict=True):
            p.requires_grad_(g)
    return counter.get_total_flops() / 1e6


@torch.no_grad()
def run_bench(
    model: DAWN,
    device: torch.device,
    dtype: str = "fp32",
    repeats: int = 10,
    warmup: int = 2,
    batch: int = 1,
    seed: int = 0,
) -> list[Timing]:
    """Time encoder, resampler, predictor rollout, one denoiser solve, action head, each round, and all."""
    if dtype not in ("fp32", "bf16"):
        raise ValueError(f"dtype must be fp32 or bf16, got {dtype!r}")
    if repeats < 1 or warmup < 0:
        raise ValueError("repeats must be >= 1 and warmup >= 0")
    cfg = model.cfg
    model = model.to(device).eval()
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if dtype == "bf16" else nullcontext()
    gen = torch.Generator(device).manual_seed(seed)
    enc = cfg.encoder
    video = torch.randn(batch, 3, enc.frames, enc.img_height, enc.img_width, generator=gen, device=device)
    ego = torch.randn(batch, cfg.conditioning.num_inputs, generator=gen, device=device)
    command = torch.randint(0, cfg.conditioning.commands, (batch,), generator=gen, device=device)
    icfg = cfg.interaction
    steps = cfg.rollout_steps
    rows: list[Timing] = []
    with autocast:
        dense = model.encoder(video)
        z = model.resampler.encode(dense)
        c = model.conditioning(ego, command)
        context = model.denoiser.memory(c, context=z)
        proposal = model.solve(c, context, PROPOSAL, generator=gen)

        def timed(name: str, fn: Callable[[], object]) -> None:
            rows.append(_timing(name, measure(fn, device, repeats, warmup)))

        timed("encoder", lambda: model.encoder(video))
        timed("resampler", lambda: model.resampler.encode(dense))
        timed("conditioning", lambda: model.conditioning(ego, command))
        if steps:
            hyp = proposal if icfg.action_to_world else None
            timed(
                f"predictor rollout ({steps} steps, {icfg.rollout_modes} modes)",
                lambda: model.rollout(z, c, hyp, steps, icfg.rollout_modes),
            )
        timed(
            f"denoiser solve ({cfg.diffusion.sample_steps} steps)",
            lambda: model.solve(c, context, PROPOSAL, generator=gen),
        )
        timed("action head", lambda: model.decode(proposal))

        # each round of the interaction loop, in order, as `DAWN.interact` runs it
        per_round: list[list[float]] = [[] for _ in range(icfg.rounds)]
        for i in range(warmup + repeats):
            shared = Conditions(model.denoiser, c)
            state: ActionState = model.solve(shared, context, PROPOSAL, generator=gen)
            for k in range(icfg.rounds):
                _sync(device)
                start = time.perf_counter()
                memory = context
                if steps:
                    z_fut = model.rollout(
                        z, c, state if icfg.action_to_world else None, steps, icfg.rollout_modes
                    )
                    if icfg.world_to_action:
                        memory = model.denoiser.memory(shared, future=z_fut)
                state = model.solve(shared, memory, k, state.trajectory, gen)
                _sync(device)
                if i >= warmup:
                    per_round[k].append((time.perf_counter() - start) * 1e3)
        rows += [_timing(f"interactive round {k + 1}", t) for k, t in enumerate(per_round)]

        def plan(k: int) -> object:
            return model.plan(video, ego, command, rounds=k, generator=gen)

        plans = time_plans(plan, icfg.rounds, icfg.horizon_s, device, repeats, warmup)
        for row in plans:
            row.mflops = plan_mflops(model, lambda k=row.rounds: plan(k))
        rows += plans
    return rows


def time_plans(
    plan: Callable[[int], object],
    rounds: int,
    horizon_s: float,
    device: torch.device,
    repeats: int,
    warmup: int,
) -> list[Timing]:
    """The plan with ``rounds`` rounds and with none, alternating run by run: [K row, K = 0 row]."""
    ks = [rounds, 0] if rounds else [0]
    times: dict[int, list[float]] = {k: [] for k in ks}
    for i in range(warmup + repeats):
        for k in ks:
            t = measure(lambda k=k: plan(k), device, 1, 0)
            if i >= warmup:
                times[k] += t
    names = {k: f"plan end to end (K={k}, T_w={horizon_s:g} s)" for k in ks}
    names[0] = "plan end to end (K=0: the proposal)"
    return [_timing(names[k], times[k], rounds=k) for k in ks]


def _plan_rows(rows: list[Timing]) -> tuple[Timing, Timing] | None:
    """The plan rows at K rounds and at K = 0; None without both."""
    plans = {r.rounds: r for r in rows if r.rounds is not None}
    full = [k for k in plans if k > 0]
    if not full or 0 not in plans:
        return None
    return plans[full[0]], plans[0]


def interaction_ratio(rows: list[Timing]) -> tuple[int, float] | None:
    """(K, median plan latency at K rounds / at K = 0): what the interaction costs; None without both."""
    pair = _plan_rows(rows)
    if pair is None:
        return None
    k, p0 = pair
    return k.rounds, k.median_ms / p0.median_ms


def arithmetic_ratio(rows: list[Timing]) -> tuple[float, float, float] | None:
    """(MFLOP at K rounds / at K = 0, GFLOP/s of the K = 0 plan, GFLOP/s of the rounds alone): what the
    ratio would be if every operation ran at one rate per FLOP, and the rates measured."""
    pair = _plan_rows(rows)
    if pair is None or pair[0].mflops is None or pair[1].mflops is None:
        return None
    k, p0 = pair
    rounds_ms = k.median_ms - p0.median_ms
    rounds_rate = (k.mflops - p0.mflops) / rounds_ms if rounds_ms > 0 else float("nan")
    return k.mflops / p0.mflops, p0.mflops / p0.median_ms, rounds_rate


def format_table(rows: list[Timing], info: dict[str, str], header: dict[str, str]) -> str:
    """Markdown: a line about the machine and the run, then one row per measurement."""
    machine = ", ".join(f"{k} {v}" for k, v in info.items())
    run = ", ".join(f"{k} {v}" for k, v in header.items())
    lines = [
        f"machine: {machine}",
        f"run: {run}",
        "",
        "| component | median ms | min ms | runs |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {r.name} | {r.median_ms:.2f} | {r.min_ms:.2f} | {r.runs} |" for r in rows]
    ratio = interaction_ratio(rows)
    if ratio is not None:
        lines += ["", f"interaction cost: plan at K = {ratio[0]} / plan at K = 0 = {ratio[1]:.2f}x (medians)"]
    arithmetic = arithmetic_ratio(rows)
    if arithmetic is not None:  # implies both plan rows, so `ratio` too
        k, p0 = _plan_rows(rows)
        lines.append(
            f"arithmetic: plan at K = {k.rounds} / plan at K = 0 = {arithmetic[0]:.2f}x "
            f"({k.mflops:.1f} / {p0.mflops:.1f} MFLOP of matrix products, convolutions and attention): "
            f"the ratio where every operation ran at one rate per FLOP; measured "
            f"{arithmetic[1]:.1f} GFLOP/s in the proposal, {arithmetic[2]:.1f} GFLOP/s in the rounds"
        )
    return "\n".join(lines)
