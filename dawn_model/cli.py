"""`dawn-model` command line."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from dawn_data.cli_support import (
    add_version_option,
    bad_input_exits_1,
    bar_progress,
    choices,
    fail,
    progress_bar,
)

app = typer.Typer(
    help="DAWN model: info, training, evaluation and benchmarks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
add_version_option(app, "dawn-model")

Protocol = choices("Protocol", ["nuscenes", "navsim"])
BenchDevice = choices("BenchDevice", ["cpu", "cuda"])
BenchDtype = choices("BenchDtype", ["fp32", "bf16"])


@app.command()
@bad_input_exits_1
def info(
    pipeline: Path = typer.Option(
        ..., "--pipeline", help="Pipeline TOML file, or a shipped pipeline's name (e.g. paper_navsim)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the counts as one JSON object."),
) -> None:
    """Print the parameter count of every module (built on the meta device: no memory needed)."""
    import dataclasses
    import json

    from dawn_model.config import load_pipeline
    from dawn_model.summary import build_meta, format_counts, parameter_counts

    cfg = load_pipeline(pipeline)
    rows = parameter_counts(build_meta(cfg.model))
    if as_json:
        doc = {
            "pipeline": cfg.name,
            "description": cfg.description,
            "modules": [dataclasses.asdict(r) for r in rows],
        }
        typer.echo(json.dumps(doc, indent=2))
    else:
        typer.echo(format_counts(cfg, rows))


@app.command()
@bad_input_exits_1
def bench(
    pipeline: Path = typer.Option(
        ..., "--pipeline", help="Pipeline TOML (or a shipped pipeline's name) giving the model configuration."
    ),
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", help="DAWN weights (.safetensors); random initialisation if left out."
    ),
    device: BenchDevice = typer.Option("cpu", "--device", help="Device to time on."),
    dtype: BenchDtype = typer.Option("fp32", "--dtype", help="fp32, or bf16 (autocast)."),
    repeats: int = typer.Option(10, "--repeats", min=1, help="Timed runs per measurement (median reported)."),
    warmup: int = typer.Option(2, "--warmup", min=0, help="Untimed runs before each measurement."),
    batch: int = typer.Option(1, "--batch", min=1, help="Samples per call."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="CPU threads for torch."),
) -> None:
    """Latency of each component and each interactive round, as a Markdown table; below it the plan's
    K-round / K = 0 cost ratio, timed and in FLOPs (matrix products, convolutions, attention): the
    floor the timed ratio reaches where every operation runs at one rate, as at a larger --batch."""
    import torch

    from dawn_model.bench import format_table, machine_info, run_bench
    from dawn_model.config import load_pipeline
    from dawn_model.dawn import DAWN
    from dawn_model.serialization import load_weights

    device, dtype = device.value, dtype.value
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda was asked for but no CUDA device is available")
    if threads:
        torch.set_num_threads(threads)
    cfg = load_pipeline(pipeline)
    torch.manual_seed(0)
    model = DAWN(cfg.model)
    if checkpoint is not None:
        load_weights(model, checkpoint)
    dev = torch.device(device)
    rows = run_bench(model, dev, dtype=dtype, repeats=repeats, warmup=warmup, batch=batch)
    icfg = cfg.model.interaction
    header = {
        "pipeline": cfg.name,
        "weights": str(checkpoint) if checkpoint else "random init",
        "dtype": dtype,
        "batch": str(batch),
        "modes": str(cfg.model.denoiser.modes),
        "solver steps": f"{cfg.model.diffusion.sample_steps} (refinement from the hypothesis: "
        f"{cfg.model.diffusion.refinement_steps})"
        if cfg.model.denoiser.refine_start == "hypothesis"
        else str(cfg.model.diffusion.sample_steps),
        "K": str(icfg.rounds),
        "T_w": f"{icfg.horizon_s:g} s",
        "latents": str(cfg.model.resampler.num_latents),
        "repeats": str(repeats),
    }
    typer.echo(format_table(rows, machine_info(dev), header))


# inference-time switches of `eval --ablate`: the same definitions as the trained coupling rows
# (dawn_model.ablate), applied to a model trained with both directions on
ABLATIONS = {
    "world-to-action": {"world_to_action": False},
    "action-to-world": {"action_to_world": False},
}
AblationSwitch = choices("AblationSwitch", list(ABLATIONS))


def _device(name: str | None):
    import torch

    try:
        return torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))
    except RuntimeError as e:
        raise typer.BadParameter(f"--device: {e}") from None


def _splits(text: str) -> list[str]:
    splits = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in splits if s not in ("train", "val", "test")]
    if bad or not splits:
        raise typer.BadParameter(f"--split takes a comma-separated list of train, val, test; got {text!r}")
    return splits


COLLISION_HELP = (
    "nuScenes collision check: geometric (the true box footprints), stp3 or uniad (that reference's "
    "agent classes, cv2 rasterisation and grid lookup, exactly, to compare with its published tables). "
    "A comma-separated list, e.g. geometric,uniad, reports each mode side by side; the first one "
    "fills the plain columns."
)
PARTIAL_FUTURES_HELP = (
    "nuScenes windows whose log ends less than 3 s after the anchor: drop them (ST-P3, VAD) or keep "
    "them as uniad does (missing steps add no L2 and no collision, but each window counts)."
)


def _nuscenes_options(protocol: str, collision: str, partial_futures: str, several: bool = True) -> dict:
    """Validated {collision: [modes], partial_futures} for the score of the nuScenes protocol."""
    from dawn_model.eval.nuscenes_metrics import COLLISION_MODES, PARTIAL_FUTURES

    modes = [m.strip() for m in collision.split(",") if m.strip()]
    if not modes or any(m not in COLLISION_MODES for m in modes) or len(set(modes)) != len(modes):
        raise typer.BadParameter(
            f"--collision takes {', '.join(COLLISION_MODES)} (comma-separated, each once); got {collision!r}"
        )
    if len(modes) > 1 and not several:
        raise typer.BadParameter("--collision takes one mode here")
    if partial_futures not in PARTIAL_FUTURES:
        raise typer.BadParameter(f"--partial-futures must be {' or '.join(PARTIAL_FUTURES)}")
    if protocol != "nuscenes" and (modes != ["geometric"] or partial_futures != "drop"):
        raise typer.BadParameter("--collision and --partial-futures apply to --protocol nuscenes")
    return {"collision": modes, "partial_futures": partial_futures}


def _interaction_options(rounds: int | None, rollout: float | None, ablate: str | None) -> dict:
    ablate = getattr(ablate, "value", ablate)
    options: dict = {}
    if rounds is not None:
        options["rounds"] = rounds
    if rollout is not None:
        options["horizon_s"] = rollout
    if ablate is not None:
        if ablate not in ABLATIONS:
            raise typer.BadParameter(f"--ablate must be one of {', '.join(ABLATIONS)}")
        options.update(ABLATIONS[ablate])
    return options


PROPOSAL_LABEL = "DAWN proposal only (K=0)"


def _setting_label(model, options: dict) -> str:
    icfg = model.cfg.interaction
    k = options.get("rounds", icfg.rounds)
    h = options.get("horizon_s", icfg.horizon_s)
    if not icfg.interactive:
        return f"DAWN one rollout then one plan (T_w={h:g} s)"
    if not icfg.refines:
        return PROPOSAL_LABEL
    off = [
        n
        for n, key in (("w/o world->action", "world_to_action"), ("w/o action->world", "action_to_world"))
        if options.get(key) is False
    ]
    return f"DAWN (K={k}, T_w={h:g} s{', ' + ', '.join(off) if off else ''})"


@app.command("eval")
@bad_input_exits_1
def eval_command(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Stage-4 run folder or checkpoint."),
    data: Path = typer.Option(..., "--data", help="Unified dataset with its window index."),
    protocol: Protocol = typer.Option(
        ..., "--protocol", help="nuscenes (L2, collision) or navsim (PDMS re-implementation)."
    ),
    split: str = typer.Option("val,test", "--split", help="Held-out splits to evaluate (comma-separated)."),
    rounds: Optional[int] = typer.Option(
        None, "--rounds", min=0, help="Interactive rounds K (default: config)."
    ),
    rollout: Optional[float] = typer.Option(None, "--rollout", min=0.0, help="World rollout T_w in seconds."),
    ablate: Optional[AblationSwitch] = typer.Option(
        None,
        "--ablate",
        help="Inference-time switch: world-to-action (refinement reads the context z) or action-to-world "
        "(the rollout ignores the action). Trained ablations: `dawn-model ablate --train`.",
    ),
    refine_steps: Optional[int] = typer.Option(
        None,
        "--refine-steps",
        min=0,
        help="Solver steps of refinements from the hypothesis (default: [model.diffusion] refine_steps; "
        "0: sample_steps).",
    ),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Report path without suffix (default: next to the run)."
    ),
    limit: Optional[int] = typer.Option(
        None, "--limit", min=1, help="Evaluate an even subset of this many windows."
    ),
    mlp_epochs: int = typer.Option(300, "--mlp-epochs", min=1, help="Training epochs of the ego-status MLP."),
    mlp_seeds: int = typer.Option(
        3,
        "--mlp-seeds",
        min=1,
        help="Seeds of each MLP baseline (--seed, --seed + 1, ...), their plans averaged: one seed's "
        "training noise is as large as the gaps the baselines measure on a small corpus.",
    ),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise and the first MLP seed."),
    collision: str = typer.Option("geometric", "--collision", help=COLLISION_HELP),
    partial_futures: str = typer.Option("drop", "--partial-futures", help=PARTIAL_FUTURES_HELP),
) -> None:
    """Evaluate DAWN on held-out windows beside constant velocity and the ego-status MLP."""
    from dawn_data.dataset import Dataset
    from dawn_model.eval.report import nuscenes_report, write_report
    from dawn_model.evaluate import (
        baselines,
        encode_windows,
        eval_windows,
        load_dawn,
        plan_latency_ms,
        plan_windows,
    )
    from dawn_model.evaluate import score as score_plans

    protocol = protocol.value
    nuscenes = protocol == "nuscenes"
    metric_options = _nuscenes_options(protocol, collision, partial_futures)
    options = _interaction_options(rounds, rollout, ablate)
    dev, splits = _device(device), _splits(split)
    # one step per stage of the evaluation (each a batched library call without hooks of its own)
    bar = progress_bar(f"eval {protocol}", "step", total=7)

    def step(label: str) -> None:
        bar.set_postfix_str(label)
        bar.update(1)

    try:
        model, ckpt_path = load_dawn(checkpoint, dev)
        if refine_steps is not None:
            model.set_refine_steps(refine_steps)
        step("model loaded")
        windows = eval_windows(Dataset(data), model, splits, limit=limit, partial_futures=nuscenes)
        bar.write(
            f"evaluating {len(windows)} windows of {data} ({split}) under the {protocol} protocol",
            file=sys.stderr,
        )
        step("windows read")
        z, c = encode_windows(model, windows)
        label = _setting_label(model, options)
        step("encoded")
        plans = {label: plan_windows(model, z, c, seed=seed, **options).trajectory}
        if options.get("rounds", model.cfg.interaction.rounds) != 0 and model.cfg.interaction.interactive:
            # K = 0 is the proposal a_0, which no interaction switch touches (a model trained as one
            # rollout then one plan makes no proposal).
            plans[PROPOSAL_LABEL] = plan_windows(model, z, c, seed=seed, rounds=0).trajectory
        step("planned")
        plans.update(baselines(windows, protocol, epochs=mlp_epochs, seed=seed, mlp_seeds=mlp_seeds))
        step("baselines")
        results = score_plans(protocol, plans, windows.scenes, **(metric_options if nuscenes else {}))
        step("scored")
        results[label]["Lat. (ms)"] = plan_latency_ms(model, windows, **options)
        step("latency")
    finally:
        bar.close()
    from dawn_model.navsim_submission import NAVSIM_VERSION

    out = out or ckpt_path.parent / f"eval-{protocol}"
    notes = [
        f"{len(windows)} windows of splits {split} of {data}; checkpoint {ckpt_path}",
        "Latency: median ms to plan one window from its clip (encoder included), batch 1.",
        f"MLP baselines: each the mean plan of {mlp_seeds} training seed{'s' if mlp_seeds > 1 else ''} "
        f"({seed}..{seed + mlp_seeds - 1}).",
    ]
    report: dict = {
        "title": f"PDMS (re-implementation, NAVSIM v{NAVSIM_VERSION})",
        "notes": notes,
        "meta": {"protocol": protocol},
    }
    if nuscenes:
        report = nuscenes_report(results, windows.scenes, notes=notes, **metric_options)
    else:
        notes.append("PDM score re-implemented on the unified schema, not NAVSIM's simulator (eval/pdms.py).")
    report["meta"].update(options)
    report["meta"]["solver_steps"] = {
        "proposal": model.cfg.diffusion.sample_steps,
        "refinement": model.cfg.diffusion.refinement_steps,
    }
    if any(s.family is not None for s in windows.scenes):
        sections, note = _family_sections(protocol, plans, windows.scenes, metric_options if nuscenes else {})
        report["sections"] = sections
        report["notes"] = [*report.get("notes", []), note]
    json_path, md_path = write_report(results, out, **report)
    typer.echo(md_path.read_text(encoding="utf-8"))
    typer.echo(f"wrote {json_path} and {md_path}", err=True)


def _family_sections(protocol: str, plans: dict, scenes: list, metric_options: dict) -> tuple[dict, str]:
    """Every metric per scenario family, and the privileged MLP's L2@3s gap in the notes."""
    from dawn_model.eval.families import GAP_FAMILIES, information_gap, per_family
    from dawn_model.evaluate import METHOD_MLP, METHOD_PRIVILEGED
    from dawn_model.evaluate import score as score_plans

    by_family = per_family(lambda p, s: score_plans(protocol, p, s, **metric_options), plans, scenes)
    gaps = information_gap(by_family, METHOD_MLP, METHOD_PRIVILEGED)
    shown = ", ".join(f"{f} {100 * gaps[f]:.0f} %" for f in GAP_FAMILIES if f in gaps)
    note = (
        "Privileged MLP: the ego-status MLP given the true scenario state at the anchor "
        "(eval/privileged.py); its L2@3s below the ego-status MLP's, the information only the image "
        f"holds: {shown or 'n/a'}."
    )
    return {f"{family} windows": rows for family, rows in by_family.items()}, note


def _float_list(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter(f"{what} takes a comma-separated list of numbers, got {text!r}") from None


def _int_list(text: str, what: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter(f"{what} takes a comma-separated list of integers, got {text!r}") from None
    if not values:
        raise typer.BadParameter(f"{what} is empty: give at least one integer")
    return values


@app.command()
@bad_input_exits_1
def ablate(
    data: Path = typer.Option(..., "--data", help="Unified dataset with its window index."),
    train: bool = typer.Option(
        False,
        "--train",
        help="The seed's ablation tables, one model trained per row (needs --pipeline). Without it: "
        "inference-time switches of the --checkpoint model.",
    ),
    pipeline: Optional[Path] = typer.Option(
        None, "--pipeline", help="With --train: the DAWN pipeline the variants are cut from."
    ),
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", help="Without --train: the stage-4 run whose switches are scored."
    ),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Folder for ablation.json/.md and the rounds plot (with --train: and the runs)."
    ),
    shared: Optional[Path] = typer.Option(
        None,
        "--shared",
        help="With --train: folder with runs/stage1..3 and cache/encoder, cache/resampler (the layout of "
        "`make demo`'s output) to reuse; whatever is missing is trained there. Default: OUT/shared.",
    ),
    epochs: Optional[int] = typer.Option(
        None,
        "--epochs",
        min=1,
        help="With --train: stage-4 epochs of every variant (default: the pipeline's).",
    ),
    tables: str = typer.Option(
        "components,rounds,rollout,coupling,tokens",
        "--tables",
        help="With --train: which tables (comma-separated); rows they share are trained once.",
    ),
    rounds: str = typer.Option("1,2,3,4,5,6", "--rounds", help="With --train: rows of the rounds table."),
    horizons: str = typer.Option("0,1,2,3,4", "--horizons", help="Rollout horizons T_w in seconds."),
    tokens: str = typer.Option("16,64", "--tokens", help="With --train: rows of the resampler tokens table."),
    protocol: Protocol = typer.Option(
        "navsim", "--protocol", help="navsim (PDMS tables, as the seed) or nuscenes."
    ),
    split: str = typer.Option("val,test", "--split", help="Held-out splits (comma-separated)."),
    limit: Optional[int] = typer.Option(
        None, "--limit", min=1, help="Score an even subset of this many windows."
    ),
    max_rounds: int = typer.Option(
        6, "--max-rounds", min=0, help="Without --train: rounds switched from K = 0 to this."
    ),
    jobs: int = typer.Option(
        1,
        "--jobs",
        min=1,
        help="With --train: variants trained at once, each in its own process with its share of the cores.",
    ),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise."),
    train_seeds: Optional[str] = typer.Option(
        None,
        "--train-seeds",
        help="With --train: stage-4 training seeds (comma-separated), each variant trained once per seed; "
        "the tables give means and a spread table each row per seed and its paired difference from full "
        "DAWN (default: the pipeline's [stage4] seed).",
    ),
    collision: str = typer.Option(
        "geometric", "--collision", help="nuScenes collision mode (one of eval's)."
    ),
    partial_futures: str = typer.Option("drop", "--partial-futures", help=PARTIAL_FUTURES_HELP),
) -> None:
    """The seed's ablation tables (components, rounds, rollout horizon with and without interaction,
    coupling directions, resampler tokens), each row a model trained for it (--train); or inference-time
    switches of one trained model, labelled as such."""
    import json

    protocol = protocol.value
    nuscenes = protocol == "nuscenes"
    if train:
        from dawn_model.config import load_pipeline
        from dawn_model.train.ablation import TrainedAblation

        if pipeline is None or checkpoint is not None:
            raise typer.BadParameter("--train takes --pipeline (and no --checkpoint)")
        if out is None:
            raise typer.BadParameter("--train needs --out, the folder its runs go to")
        runner = TrainedAblation(
            load_pipeline(pipeline),
            data,
            out,
            shared=shared,
            epochs=epochs,
            tables=[t.strip() for t in tables.split(",") if t.strip()],
            rounds=[int(r) for r in _float_list(rounds, "--rounds")],
            horizons=_float_list(horizons, "--horizons"),
            tokens=[int(t) for t in _float_list(tokens, "--tokens")],
            protocol=protocol,
            splits=_splits(split),
            limit=limit,
            seed=seed,
            device=device,
            jobs=jobs,
            train_seeds=None if train_seeds is None else _int_list(train_seeds, "--train-seeds"),
        )
        runner.run()
        typer.echo((out / "ablation.md").read_text(encoding="utf-8"))
        typer.echo(f"wrote {out}/ablation.md, ablation.json and rounds.png", err=True)
        return

    from dawn_data.dataset import Dataset
    from dawn_data.staging import write_text_atomic
    from dawn_model.ablate import headline, markdown_switches, run_switches
    from dawn_model.evaluate import eval_windows, load_dawn
    from dawn_model.visualize import plot_metric_vs_rounds

    if (
        checkpoint is None
        or pipeline is not None
        or shared is not None
        or epochs is not None
        or train_seeds is not None
    ):
        raise typer.BadParameter(
            "without --train, pass --checkpoint (and none of --pipeline/--shared/--epochs/--train-seeds)"
        )
    metric_options = _nuscenes_options(protocol, collision, partial_futures, several=False)
    model, ckpt_path = load_dawn(checkpoint, _device(device))
    windows = eval_windows(
        Dataset(data), model, _splits(split), limit=limit, with_train=False, partial_futures=nuscenes
    )
    hs = _float_list(horizons, "--horizons")
    bar = progress_bar("ablate (switches)", "setting", total=max_rounds + 1 + len(hs) + 1)

    def progress(label: str) -> None:
        bar.set_postfix_str(label)
        bar.update(1)

    result = run_switches(
        model,
        windows,
        protocol,
        rounds=range(0, max_rounds + 1),
        horizons=hs,
        seed=seed,
        progress=progress,
        metric_options=metric_options if nuscenes else None,
    )
    bar.close()
    out = out or ckpt_path.parent / f"ablation-{protocol}"
    out.mkdir(parents=True, exist_ok=True)
    setting = f"collision {collision}, partial futures {partial_futures}, " if nuscenes else ""
    text = f"# DAWN inference-time switches ({protocol}, {setting}{len(windows)} windows)\n\n" + (
        markdown_switches(result, protocol, model.cfg.interaction.train_rounds)
    )
    write_text_atomic(out / "ablation.md", text)
    report = {"kind": "inference-time switches", **result}
    write_text_atomic(out / "ablation.json", json.dumps(report, indent=2) + "\n")
    plot_metric_vs_rounds(
        result["rounds"], headline(protocol), out / "rounds.png", f"{headline(protocol)} vs rounds (switched)"
    )
    typer.echo(text)
    typer.echo(f"wrote {out}/ablation.md, ablation.json and rounds.png", err=True)


@app.command()
@bad_input_exits_1
def visualize(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Stage-4 run folder or checkpoint."),
    data: Path = typer.Option(..., "--data", help="Unified dataset with its window index."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the pictures."),
    rrd: Optional[Path] = typer.Option(
        None,
        "--rrd",
        help="Also (or instead) write FILE.rrd, a Rerun recording of the drawn windows: every round's "
        "modes and scores, the decoded plan, the recorded future (needs rerun-sdk).",
    ),
    windows_count: int = typer.Option(8, "--windows", min=1, help="Number of windows to draw."),
    split: str = typer.Option("val,test", "--split", help="Splits to draw windows from (comma-separated)."),
    window: Optional[list[str]] = typer.Option(
        None,
        "--window",
        help="Draw this window (LOG_ID/ANCHOR; repeat for several) instead of evenly spaced ones.",
    ),
    family: Optional[str] = typer.Option(
        None,
        "--family",
        help="Draw only windows of this scenario family (the anchor frame's scenario: light, pedestrian, "
        "stopped, cutin, bend, straight).",
    ),
    protocol: Protocol = typer.Option("navsim", "--protocol", help="Metric of the rounds plot."),
    rounds_plot: bool = typer.Option(
        True, "--rounds-plot/--no-rounds-plot", help="Also plot the metric vs K."
    ),
    limit: int = typer.Option(64, "--limit", min=1, help="Windows scored for the rounds plot."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise."),
) -> None:
    """Front view with the planned modes and the recorded future, a BEV panel, and the metric vs rounds;
    or a Rerun recording of every round."""
    from dawn_data.dataset import Dataset
    from dawn_model.ablate import Ablation, headline
    from dawn_model.evaluate import encode_windows, eval_windows, load_dawn, plan_windows
    from dawn_model.visualize import plot_metric_vs_rounds, write_rounds_rrd, write_window_panels

    protocol = protocol.value
    if out is None and rrd is None:
        raise typer.BadParameter("give --out FOLDER, --rrd FILE.rrd, or both")
    model, _ = load_dawn(checkpoint, _device(device))
    ds = Dataset(data)
    count = max(windows_count, len(window or []))
    few = eval_windows(
        ds, model, _splits(split), limit=count, with_train=False, window_ids=window, family=family
    )
    z, c = encode_windows(model, few)
    paths = []
    if rrd is not None:
        paths.append(write_rounds_rrd(few, model, z, c, rrd, seed=seed))
    if out is not None:
        paths += write_window_panels(few, plan_windows(model, z, c, seed=seed), out, count)
    if rounds_plot and out is not None:
        scored = eval_windows(ds, model, _splits(split), limit=limit, with_train=False)
        ab = Ablation(model, scored, protocol, seed)
        rows = {str(k): ab.run(latency=False, rounds=k) for k in range(0, 7)}
        paths.append(
            plot_metric_vs_rounds(
                rows, headline(protocol), out / "rounds.png", f"{headline(protocol)} vs rounds"
            )
        )
    for p in paths:
        typer.echo(f"wrote {p}")


@app.command()
@bad_input_exits_1
def plan(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Stage-4 run folder or checkpoint."),
    data: Path = typer.Option(..., "--data", help="Unified dataset with its window index."),
    window: str = typer.Option(..., "--window", help="Window id (LOG_ID/ANCHOR) to plan for."),
    prompt_trajectory: Optional[Path] = typer.Option(
        None,
        "--prompt-trajectory",
        help="JSON list of [x, y, yaw] poses to refine instead of planning from scratch.",
    ),
    rounds: Optional[int] = typer.Option(
        None, "--rounds", min=0, help="Interactive rounds K (default: config)."
    ),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise."),
) -> None:
    """Plan one window (from scratch, or refining a trajectory prompt); prints the poses as JSON."""
    import json

    import numpy as np
    import polars as pl
    import torch

    from dawn_data.dataset import Dataset
    from dawn_data.errors import DawnDataError
    from dawn_data.targets import window_targets
    from dawn_data.windows import find_windows
    from dawn_model.evaluate import EvalWindows, encode_windows, load_dawn

    model, _ = load_dawn(checkpoint, _device(device))
    ds = Dataset(data)
    windows, _ = find_windows(ds, model.cfg.encoder.frames, model.cfg.predictor.target_frames)
    row = windows.filter(pl.col("window_id") == window)
    if row.height != 1:
        raise DawnDataError(ds.root / "index", f"no window {window!r} in the index")
    t = window_targets(
        ds,
        row,
        model.cfg.conditioning.ego_features,
        model.cfg.trajectory.poses,
        model.cfg.conditioning.history_poses,
    )
    z, c = encode_windows(model, EvalWindows(ds, row, [], t.ego_status, t.command))
    options = {} if rounds is None else {"rounds": rounds}
    if prompt_trajectory is not None:
        try:
            poses = np.asarray(json.loads(prompt_trajectory.read_text(encoding="utf-8")), dtype=np.float32)
        except (OSError, ValueError) as e:
            raise DawnDataError(prompt_trajectory, f"not a JSON list of [x, y, yaw] poses ({e})") from e
        if poses.shape != (model.cfg.trajectory.poses, 3):
            raise DawnDataError(
                prompt_trajectory,
                f"needs {model.cfg.trajectory.poses} poses of [x, y, yaw], got shape {poses.shape}",
            )
        options["prompt"] = torch.from_numpy(poses)[None].to(z.device)
    gen = torch.Generator(device=z.device).manual_seed(seed)
    with torch.no_grad():
        res = model.interact(z, c, generator=gen, **options)
    typer.echo(
        json.dumps(
            {
                "window": window,
                "trajectory": res.trajectory[0].cpu().numpy().round(4).tolist(),
                "modes": res.modes[0].cpu().numpy().round(4).tolist(),
                "scores": res.scores[0].cpu().numpy().round(4).tolist(),
                "recorded": t.trajectory[0].round(4).tolist(),
            }
        )
    )


SubmissionSplit = choices("SubmissionSplit", ["train", "val", "test", "all"])


@app.command("navsim-submission")
@bad_input_exits_1
def navsim_submission(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Stage-4 run folder or checkpoint."),
    data: Path = typer.Option(
        ...,
        "--data",
        help="Unified dataset converted from NAVSIM's OpenScene logs (dawn-data convert navsim).",
    ),
    out: Path = typer.Option(..., "--out", help="Submission file to write (submission.pkl)."),
    split: SubmissionSplit = typer.Option("test", "--split", help="Logs to plan (all: every log)."),
    tokens: Optional[Path] = typer.Option(
        None, "--tokens", help="Text file of scene tokens, one a line: plan only these."
    ),
    team_name: str = typer.Option("", "--team-name", help="Submission field team_name."),
    authors: str = typer.Option("", "--authors", help="Submission field authors."),
    email: str = typer.Option("", "--email", help="Submission field email."),
    institution: str = typer.Option("", "--institution", help="Submission field institution."),
    country: str = typer.Option("", "--country", help="Submission field 'country / region'."),
    rounds: Optional[int] = typer.Option(
        None, "--rounds", min=0, help="Interactive rounds K (default: config)."
    ),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise."),
) -> None:
    """Write NAVSIM's submission file (v1.1 format, keyed by scene token) through DawnNavsimAgent, for
    NAVSIM's run_pdm_score_from_submission; needs the navsim package."""
    from dawn_data.dataset import Dataset
    from dawn_model.navsim_submission import NAVSIM_VERSION, read_tokens, write_submission

    dev = _device(device)
    try:
        from dawn_model.navsim_agent import DawnNavsimAgent
    except ImportError as e:
        fail(str(e))
    agent = DawnNavsimAgent(str(checkpoint), device=str(dev), rounds=rounds, seed=seed)
    team = {
        "team_name": team_name,
        "authors": authors,
        "email": email,
        "institution": institution,
        "country / region": country,
    }
    wanted = read_tokens(tokens) if tokens is not None else None
    splits = None if split.value == "all" else [split.value]
    with progress_bar("navsim-submission", "scene") as bar:
        count = write_submission(agent, Dataset(data), out, splits, wanted, team, progress=bar_progress(bar))
    typer.echo(f"wrote {count} predictions (NAVSIM v{NAVSIM_VERSION} submission format) to {out}")


def _register_training() -> None:
    from dawn_model.train.cli import plot_run, train

    app.command("train")(train)
    app.command("plot-run")(plot_run)


_register_training()


def main() -> None:
    app()
