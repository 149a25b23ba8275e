"""`dawn-model` command line."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from dawn_data.cli_support import bad_input_exits_1

app = typer.Typer(
    help="DAWN model: info, training, evaluation and benchmarks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
@bad_input_exits_1
def info(
    pipeline: Path = typer.Option(..., "--pipeline", help="Pipeline TOML, e.g. pipelines/paper_navsim.toml."),
) -> None:
    """Print the parameter count of every module (built on the meta device: no memory needed)."""
    from dawn_model.config import load_pipeline
    from dawn_model.summary import build_meta, format_counts, parameter_counts

    cfg = load_pipeline(pipeline)
    typer.echo(format_counts(cfg, parameter_counts(build_meta(cfg.model))))


@app.command()
@bad_input_exits_1
def bench(
    pipeline: Path = typer.Option(..., "--pipeline", help="Pipeline TOML giving the model configuration."),
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", help="DAWN weights (.safetensors); random initialisation if left out."
    ),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    dtype: str = typer.Option("fp32", "--dtype", help="fp32, or bf16 (autocast)."),
    repeats: int = typer.Option(10, "--repeats", min=1, help="Timed runs per measurement (median reported)."),
    warmup: int = typer.Option(2, "--warmup", min=0, help="Untimed runs before each measurement."),
    batch: int = typer.Option(1, "--batch", min=1, help="Samples per call."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="CPU threads for torch."),
) -> None:
    """Latency of each component and each interactive round, as a Markdown table."""
    import torch

    from dawn_model.bench import format_table, machine_info, run_bench
    from dawn_model.config import load_pipeline
    from dawn_model.dawn import DAWN
    from dawn_model.serialization import load_weights

    if device not in ("cpu", "cuda"):
        raise typer.BadParameter(f"--device must be cpu or cuda, got {device!r}")
    if dtype not in ("fp32", "bf16"):
        raise typer.BadParameter(f"--dtype must be fp32 or bf16, got {dtype!r}")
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
        "solver steps": str(cfg.model.diffusion.sample_steps),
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


def _device(name: str | None):
    import torch

    return torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))


def _splits(text: str) -> list[str]:
    splits = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in splits if s not in ("train", "val", "test")]
    if bad or not splits:
        raise typer.BadParameter(f"--split takes a comma-separated list of train, val, test; got {text!r}")
    return splits


def _interaction_options(rounds: int | None, rollout: float | None, ablate: str | None) -> dict:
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
    protocol: str = typer.Option(..., "--protocol", help="nuscenes (L2, collision) or navsim (PDMS)."),
    split: str = typer.Option("val,test", "--split", help="Held-out splits to evaluate (comma-separated)."),
    rounds: Optional[int] = typer.Option(
        None, "--rounds", min=0, help="Interactive rounds K (default: config)."
    ),
    rollout: Optional[float] = typer.Option(None, "--rollout", min=0.0, help="World rollout T_w in seconds."),
    ablate: Optional[str] = typer.Option(
        None,
        "--ablate",
        help="Inference-time switch: world-to-action (refinement reads the context z) or action-to-world "
        "(the rollout ignores the action). Trained ablations: `dawn-model ablate --train`.",
    ),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Report path without suffix (default: next to the run)."
    ),
    limit: Optional[int] = typer.Option(
        None, "--limit", min=1, help="Evaluate an even subset of this many windows."
    ),
    mlp_epochs: int = typer.Option(300, "--mlp-epochs", min=1, help="Training epochs of the ego-status MLP."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise and the MLP baseline."),
) -> None:
    """Evaluate DAWN on held-out windows beside constant velocity and the ego-status MLP."""
    from dawn_data.dataset import Dataset
    from dawn_model.eval.report import write_report
    from dawn_model.evaluate import (
        baselines,
        encode_windows,
        eval_windows,
        load_dawn,
        plan_latency_ms,
        plan_windows,
    )
    from dawn_model.evaluate import score as score_plans

    if protocol not in ("nuscenes", "navsim"):
        raise typer.BadParameter("--protocol must be nuscenes or navsim")
    options = _interaction_options(rounds, rollout, ablate)
    model, ckpt_path = load_dawn(checkpoint, _device(device))
    windows = eval_windows(Dataset(data), model, _splits(split), limit=limit)
    typer.echo(
        f"evaluating {len(windows)} windows of {data} ({split}) under the {protocol} protocol", err=True
    )
    z, c = encode_windows(model, windows)
    label = _setting_label(model, options)
    plans = {label: plan_windows(model, z, c, seed=seed, **options).trajectory}
    if options.get("rounds", model.cfg.interaction.rounds) != 0 and model.cfg.interaction.interactive:
        # K = 0 is the proposal a_0, which no interaction switch touches (a model trained as one rollout
        # then one plan makes no proposal).
        plans[PROPOSAL_LABEL] = plan_windows(model, z, c, seed=seed, rounds=0).trajectory
    plans.update(baselines(windows, protocol, epochs=mlp_epochs, seed=seed))
    results = score_plans(protocol, plans, windows.scenes)
    results[label]["Lat. (ms)"] = plan_latency_ms(model, windows, **options)
    title = "PDMS (re-implementation)" if protocol == "navsim" else "nuScenes open-loop planning"
    out = out or ckpt_path.parent / f"eval-{protocol}"
    notes = [
        f"{len(windows)} windows of splits {split} of {data}; checkpoint {ckpt_path}",
        "Latency: median ms to plan one window from its clip (encoder included), batch 1.",
    ]
    if protocol == "navsim":
        notes.append("PDM score re-implemented on the unified schema, not NAVSIM's simulator (eval/pdms.py).")
    json_path, md_path = write_report(
        results, out, title=title, notes=notes, meta={"protocol": protocol, **options}
    )
    typer.echo(md_path.read_text(encoding="utf-8"))
    typer.echo(f"wrote {json_path} and {md_path}", err=True)


def _float_list(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter(f"{what} takes a comma-separated list of numbers, got {text!r}") from None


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
    protocol: str = typer.Option(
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
) -> None:
    """The seed's ablation tables (components, rounds, rollout horizon with and without interaction,
    coupling directions, resampler tokens), each row a model trained for it (--train); or inference-time
    switches of one trained model, labelled as such."""
    import json

    if protocol not in ("nuscenes", "navsim"):
        raise typer.BadParameter("--protocol must be nuscenes or navsim")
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
        )
        runner.run()
        typer.echo((out / "ablation.md").read_text(encoding="utf-8"))
        typer.echo(f"wrote {out}/ablation.md, ablation.json and rounds.png", err=True)
        return

    from tqdm import tqdm

    from dawn_data.dataset import Dataset
    from dawn_model.ablate import headline, markdown_switches, run_switches
    from dawn_model.evaluate import eval_windows, load_dawn
    from dawn_model.visualize import plot_metric_vs_rounds

    if checkpoint is None or pipeline is not None or shared is not None or epochs is not None:
        raise typer.BadParameter(
            "without --train, pass --checkpoint (and none of --pipeline/--shared/--epochs)"
        )
    model, ckpt_path = load_dawn(checkpoint, _device(device))
    windows = eval_windows(Dataset(data), model, _splits(split), limit=limit, with_train=False)
    hs = _float_list(horizons, "--horizons")
    bar = tqdm(desc="ablate (switches)", total=max_rounds + 1 + len(hs) + 1, unit="setting")

    def progress(label: str) -> None:
        bar.set_postfix_str(label)
        bar.update(1)

    result = run_switches(
        model, windows, protocol, rounds=range(0, max_rounds + 1), horizons=hs, seed=seed, progress=progress
    )
    bar.close()
    out = out or ckpt_path.parent / f"ablation-{protocol}"
    out.mkdir(parents=True, exist_ok=True)
    text = f"# DAWN inference-time switches ({protocol}, {len(windows)} windows)\n\n" + markdown_switches(
        result, protocol, model.cfg.interaction.train_rounds
    )
    tmp = out / ".ablation.md.tmp"
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out / "ablation.md")
    tmp = out / ".ablation.json.tmp"
    tmp.write_text(
        json.dumps({"kind": "inference-time switches", **result}, indent=2) + "\n", encoding="utf-8"
    )
    tmp.replace(out / "ablation.json")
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
    out: Path = typer.Option(..., "--out", help="Folder for the pictures."),
    windows_count: int = typer.Option(8, "--windows", min=1, help="Number of windows to draw."),
    split: str = typer.Option("val,test", "--split", help="Splits to draw windows from (comma-separated)."),
    protocol: str = typer.Option(
        "navsim", "--protocol", help="Metric of the rounds plot: navsim or nuscenes."
    ),
    rounds_plot: bool = typer.Option(
        True, "--rounds-plot/--no-rounds-plot", help="Also plot the metric vs K."
    ),
    limit: int = typer.Option(64, "--limit", min=1, help="Windows scored for the rounds plot."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: GPU if any)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the diffusion noise."),
) -> None:
    """Front view with the planned modes and the recorded future, a BEV panel, and the metric vs rounds."""
    from dawn_data.dataset import Dataset
    from dawn_model.ablate import Ablation, headline
    from dawn_model.evaluate import encode_windows, eval_windows, load_dawn, plan_windows
    from dawn_model.visualize import plot_metric_vs_rounds, write_window_panels

    model, _ = load_dawn(checkpoint, _device(device))
    ds = Dataset(data)
    few = eval_windows(ds, model, _splits(split), limit=windows_count, with_train=False)
    z, c = encode_windows(model, few)
    paths = write_window_panels(few, plan_windows(model, z, c, seed=seed), out, windows_count)
    if rounds_plot:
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
    from dawn_model.evaluate import EvalWindows, encode_windows, load_dawn
    from dawn_model.train.windows import find_windows, window_targets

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


def _register_training() -> None:
    from dawn_model.train.cli import plot_run, train

    app.command("train")(train)
    app.command("plot-run")(plot_run)


_register_training()


def main() -> None:
    app()
