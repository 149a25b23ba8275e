"""Does the stage-1 encoder keep a traffic light's phase? Stage-1 variants probed on a light-only corpus.

DAWN reads the camera only through the encoder's tokens: what stage 1 drops, no later stage can get
back. `latent_probe.py` found the demo encoder's tokens blind to the light on the demo's 136 light
windows, too few to tell a weak probe from a blind encoder. This script asks the question on a corpus
of signalised junctions only and puts the encoder beside readers of the raw pixels:

* the probe corpus: `dawn-data synth navsim --scenarios light` (`--logs`, `--seconds`, `--seed`), converted
  at the pipeline's size and indexed, or `--probe-data` (a converted, indexed scenario dataset);
* the label: "light stops the ego" (`latent_probe.py`'s: the nearest stop line within 60 m shows red,
  amber or a flashing green, against green), on the windows with such a light;
* controls: the ego-status reader (what a camera-free planner has), a small CNN on the anchor frame, and
  the token reader on the anchor frame's raw pixel patches (16 and 8 px): whether the reader can find
  the lamp at all when the pixels are handed to it whole; and on a fixed random projection, as wide as
  the pipeline's encoder, of the anchor frame's 16-px patches and of the two-frame 16-px tubelets the
  encoder embeds: what a linear embedding of that width can keep before any training;
* trained runs (`--run NAME=RUN`, a stage-2 or later run): its encoder's tokens and its resampler's z,
  what the planner is given, each read by the same token reader;
* the variants (`--variants`): stage 1 of the pipeline trained on `--train-data` (the demo's corpus) with
  the patch size, width, tubelet, mask generators, pixel term and epochs of each row (`VARIANTS`), and
  untrained encoders (one step at the warm-up's first learning rate) as the floor a training objective
  should stay above. Each variant's encoder tokens of the probe corpus are cached and read by the same
  token reader.

Every score is out of fold over whole logs (`latent_probe.py`: balanced accuracy / ROC AUC, 0.50 is
chance). Runs and caches are kept in `--out` and reused by a later run.

    python benchmarks/encoder_light.py --train-data demo_out/datasets/navsim --out /tmp/encoder-light
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import latent_probe as lp  # noqa: E402  (the probe's labels, readers and scores)

from dawn_data.convert import ConvertOptions, convert  # noqa: E402
from dawn_data.dataset import Dataset, windows_filename  # noqa: E402
from dawn_data.synth import get_writer  # noqa: E402
from dawn_data.windows import build_index  # noqa: E402
from dawn_model.config import PipelineConfig, load_pipeline  # noqa: E402
from dawn_model.eval.baselines import ego_status_features  # noqa: E402
from dawn_model.train.masks import VJEPA2_MASKS, BlockMaskSpec  # noqa: E402

FUTURE = 12
# mask generator sets of stage 1: V-JEPA 2's two (boxes through the whole clip in time), and the same
# with a third whose target lies in one temporal slice only, so that what persists over the clip (a
# lamp's colour) can be predicted from the other slice at the same place
MASKS: dict[str, tuple[BlockMaskSpec, ...]] = {
    "vjepa2": VJEPA2_MASKS,
    "vjepa2 + half-clip boxes": VJEPA2_MASKS
    + (BlockMaskSpec(spatial_scale=(0.15, 0.15), temporal_scale=(0.5, 0.5), num_blocks=8),),
    "vjepa2 + whole slice": VJEPA2_MASKS
    + (
        BlockMaskSpec(
            spatial_scale=(1.0, 1.0), temporal_scale=(0.5, 0.5), aspect_ratio=(0.5, 0.5), num_blocks=1
        ),
    ),
}


@dataclass(frozen=True)
class Variant:
    patch: int
    masks: str
    epochs: int
    max_steps: int | None = None  # 1: an untrained encoder (its first step only)
    dim: int | None = None  # encoder width; None: the pipeline's
    tubelet: int | None = None  # frames per token; None: the pipeline's
    pixel: float = 0.0  # weight of stage 1's pixel term ([stage1] pixel_weight); 0: none

    def describe(self) -> str:
        trained = "untrained (1 step)" if self.max_steps == 1 else f"{self.epochs} epochs"
        width = f", width {self.dim}" if self.dim else ""
        tubelet = f", tubelet {self.tubelet}" if self.tubelet else ""
        pixel = f" + pixels x {self.pixel:g}" if self.pixel else ""
        return f"patch {self.patch}{width}{tubelet}, {self.masks}{pixel}, {trained}"


VARIANTS: dict[str, Variant] = {
    "untrained": Variant(16, "vjepa2", 2, max_steps=1),
    "demo": Variant(16, "vjepa2", 2),
    "demo-16ep": Variant(16, "vjepa2", 16),
    "half-clip": Variant(16, "vjepa2 + half-clip boxes", 2),
    "half-clip-16ep": Variant(16, "vjepa2 + half-clip boxes", 16),
    "slice": Variant(16, "vjepa2 + whole slice", 2),
    "slice-16ep": Variant(16, "vjepa2 + whole slice", 16),
    "untrained-p8": Variant(8, "vjepa2", 2, max_steps=1),
    "demo-p8": Variant(8, "vjepa2", 2),
    "slice-p8": Variant(8, "vjepa2 + whole slice", 2),
    "untrained-w384": Variant(16, "vjepa2", 2, max_steps=1, dim=384),
    "demo-w384": Variant(16, "vjepa2", 2, dim=384),
    "untrained-t1": Variant(16, "vjepa2", 2, max_steps=1, tubelet=1),
    "demo-t1": Variant(16, "vjepa2", 2, tubelet=1),
    "pixel": Variant(16, "vjepa2", 2, pixel=1.0),
    "pixel-8ep": Variant(16, "vjepa2", 8, pixel=1.0),
    "pixel-p8": Variant(8, "vjepa2", 2, pixel=1.0),
}


def variant_pipeline(base: PipelineConfig, v: Variant) -> PipelineConfig:
    enc = base.model.encoder
    encoder = dataclasses.replace(
        enc, patch_size=v.patch, dim=v.dim or enc.dim, tubelet_size=v.tubelet or enc.tubelet_size
    )
    return dataclasses.replace(
        base,
        model=dataclasses.replace(base.model, encoder=encoder),
        stage1=dataclasses.replace(base.stage1, epochs=v.epochs, pixel_weight=v.pixel),
    )


def train_stage1(pipeline: PipelineConfig, v: Variant, data: Path, run: Path) -> None:
    from dawn_model.train.distributed import init_distributed, shutdown
    from dawn_model.train.loop import LoopOptions, run_training
    from dawn_model.train.stages import stage

    env = init_distributed("cpu")
    try:
        task = stage(1).task_class()(
            pipeline,
            data=data,
            split="train",
            num_workers=1,
            mask_specs=MASKS[v.masks],
        )
        # an interrupted run resumes from its last checkpoint; a finished one returns at once
        opts = LoopOptions(
            run=run,
            resume=(run / "run.json").exists(),
            max_steps=v.max_steps,
            tensorboard=False,
            extra_run_info={"masks": v.masks, "pixel_weight": v.pixel},
        )
        run_training(task, pipeline, pipeline.stage1, env, opts)
    finally:
        shutdown(env)


def probe_corpus(args: argparse.Namespace, size: tuple[int, int]) -> Dataset:
    root = args.out / "probe-data"
    if args.probe_data is None and not (root / "ds" / "meta" / "info.json").exists():
        shutil.rmtree(root, ignore_errors=True)  # what an interrupted run left of it: made again
        get_writer("navsim")(
            root / "src", logs=args.logs, seconds=args.seconds, seed=args.seed, scenarios="light"
        )
        options = ConvertOptions(width=size[0], height=size[1])
        convert("navsim", root / "src", root / "ds", options=options, workers=args.workers, overwrite=True)
    ds = Dataset(args.probe_data or root / "ds")
    if not (ds.root / "index" / windows_filename(lp.HISTORY, FUTURE, 1)).exists():
        build_index(ds, lp.HISTORY, FUTURE, 1)
    return ds


def cache_complete(cache: Path) -> bool:
    """Whether `cache` holds a finished latent cache (an interrupted one is built again, resumed)."""
    manifest = cache / "manifest.json"
    return manifest.exists() and bool(json.loads(manifest.read_text(encoding="utf-8")).get("complete"))


def named_runs(specs: list[str]) -> dict[str, Path]:
    """``--run NAME=RUN`` arguments -> {NAME: RUN}; ValueError for a malformed or repeated one."""
    runs: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path or "/" in name:
            raise ValueError(f"--run takes NAME=RUN (a name without '/', then a run folder), got {spec!r}")
        if name in runs:
            raise ValueError(f"--run name {name!r} given twice")
        runs[name] = Path(path)
    return runs


def raw_patches(frames: np.ndarray, patch: int) -> np.ndarray:
    """(B, N, 3 * patch^2) float32 patches of (B, 3, H, W) uint8 frames, in the encoder's row-major order."""
    b, c, h, w = frames.shape
    x = frames.astype(np.float32).reshape(b, c, h // patch, patch, w // patch, patch) / 255.0
    return x.transpose(0, 2, 4, 1, 3, 5).reshape(b, (h // patch) * (w // patch), c * patch * patch)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pipeline", type=Path, default=Path("pipelines/demo.toml"), help="base pipeline")
    ap.add_argument(
        "--train-data", type=Path, required=True, help="dataset stage 1 trains on (its train split)"
    )
    ap.add_argument(
        "--out", type=Path, required=True, help="work folder: probe corpus, runs, caches (reused)"
    )
    ap.add_argument(
        "--probe-data", type=Path, help="a converted scenario dataset to probe instead of synthesising"
    )
    ap.add_argument("--logs", type=int, default=40, help="light logs of the synthesised probe corpus")
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds per probe log")
    ap.add_argument("--seed", type=int, default=21, help="probe corpus seed (the demo's corpus is seed 0)")
    ap.add_argument("--workers", type=int, default=2, help="conversion workers")
    ap.add_argument(
        "--variants", default=",".join(VARIANTS), help=f"comma-separated, of: {', '.join(VARIANTS)}"
    )
    ap.add_argument("--reader-epochs", type=int, default=8, help="epochs of each reader per fold")
    ap.add_argument("--no-controls", action="store_true", help="leave out the CNN and raw-patch readers")
    ap.add_argument(
        "--run",
        action="append",
        default=[],
        metavar="NAME=RUN",
        help="a trained stage-2 (or later) run: read its encoder's tokens and its resampler's z, what the "
        "planner is given, of the probe corpus (repeatable)",
    )
    args = ap.parse_args()
    try:
        runs = named_runs(args.run)
    except ValueError as e:
        ap.error(str(e))
    names = [n for n in args.variants.split(",") if n]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    t0 = time.perf_counter()
    base = load_pipeline(args.pipeline)
    ds = probe_corpus(args, (base.data.width, base.data.height))
    scenes = lp.load_scenes(ds, history=lp.HISTORY, future=FUTURE)
    y = lp.labels(scenes)["light stops"]
    groups = np.array([s.log_id for s in scenes])
    light = np.isfinite(y)
    print(
        f"probe corpus {ds.root}: {len(scenes)} windows of {len(np.unique(groups))} logs, "
        f"{int(light.sum())} with a light within 60 m ({int(np.nansum(y))} stop, {int((y == 0).sum())} go)\n"
    )
    print("| reader | reads | balanced accuracy / AUC |")
    print("|---|---|---:|")

    def row(name: str, reads: str, make, xs: tuple[np.ndarray, ...]) -> None:
        score = lp.reader_out_of_fold(make, xs, y, groups, args.reader_epochs)
        keep = np.isfinite(score) & light
        ba, auc = lp.balanced_accuracy(y[keep], score[keep]), lp.roc_auc(y[keep], score[keep])
        print(f"| {name} | {reads} | {ba:.2f} / {auc:.2f} |", flush=True)

    ego = ego_status_features(lp.stack_scenes(scenes))
    row(
        "ego status",
        "velocity, acceleration, yaw rate, command, past poses",
        partial(lp.TokenReader, 0, 0, ego.shape[1]),
        (lp.standardise(ego),),
    )
    if not args.no_controls:
        frames = lp.anchor_frames(ds, scenes)
        row("frame CNN", "the anchor frame", lp.FrameCNN, (frames,))
        for patch in (16, 8):
            tokens = raw_patches(frames, patch)
            row(
                f"raw {patch}-px patches",
                "the anchor frame's pixels, one token per patch",
                partial(lp.TokenReader, *tokens.shape[1:]),
                (lp.standardise(tokens),),
            )
        # What a patch-16, 96-wide embedding can keep, before any training: a fixed random projection
        # of the anchor frame's patches, and of the two-frame tubelets the encoder embeds
        previous = lp.anchor_frames(ds, scenes, before=1)
        rng = np.random.default_rng(0)
        width = base.model.encoder.dim
        for name, tokens in (
            ("16-px patches", raw_patches(frames, 16)),
            ("16-px tubelets", np.concatenate([raw_patches(previous, 16), raw_patches(frames, 16)], axis=2)),
        ):
            projected = tokens @ (rng.standard_normal((tokens.shape[2], width)) / np.sqrt(tokens.shape[2]))
            row(
                f"raw {name}, random projection to {width}",
                "anchor frame" if name.endswith("patches") else "the frame before and the anchor frame",
                partial(lp.TokenReader, *projected.shape[1:]),
                (lp.standardise(projected.astype(np.float32)),),
            )
    from dawn_model.train.cache_latents import build_cache

    for name in names:
        v = VARIANTS[name]
        run, cache = args.out / "runs" / name, args.out / "caches" / name
        if not cache_complete(cache):
            train_stage1(variant_pipeline(base, v), v, args.train_data, run)
            build_cache(
                ds.root, run, "encoder", cache, dtype="fp32", precision="fp32", device="cpu", progress=False
            )
        tokens = lp.cache_tokens(cache, scenes, "dense")
        row(
            f"encoder `{name}`",
            f"tokens of {v.describe()}",
            partial(lp.TokenReader, *tokens.shape[1:]),
            (lp.standardise(tokens),),
        )
    for name, run in runs.items():
        for level, field, what in (("encoder", "dense", "encoder tokens"), ("resampler", "z", "resampler z")):
            cache = args.out / "caches" / f"run-{name}-{level}"
            # a cache of these weights is resumed or kept; one of other weights (a name given again to
            # another run) is rewritten
            build_cache(
                ds.root,
                run,
                level,
                cache,
                dtype="fp32",
                precision="fp32",
                device="cpu",
                overwrite=True,
                progress=False,
            )
            tokens = lp.cache_tokens(cache, scenes, field)
            row(
                f"run `{name}`, {what}",
                f"{what} of {run}",
                partial(lp.TokenReader, *tokens.shape[1:]),
                (lp.standardise(tokens),),
            )
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
