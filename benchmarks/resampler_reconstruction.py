"""Does a stage-2 resampler's latent world z hold the image? Held-out reconstruction against controls.

Stage 2 trains the resampler R to compress a window's dense encoder tokens into z, and a decoder to
read the tokens back. A low reconstruction loss says little by itself: the tokens share a large mean
over windows, and a decoder that ignores z and writes that mean scores the same loss every window.
This script scores a trained run on the encoder-level cache it was trained from, per split:

* `R^2`: 1 - (reconstruction error) / (error of the training windows' mean window), both summed over
  every token and channel: 0 means z carries nothing beyond the mean, 1 a perfect reconstruction;
* the same for a linear code of the dense tokens: their top-k principal components, fitted on the
  training windows (k = 16, 64, 256; z holds num_latents x latent_dim numbers), the level an
  auto-encoder of that size could reach without learning anything nonlinear;
* the spread of z over windows: the share of its across-window variance in its first principal
  component (near 1: every window gets nearly the same z, moved along one direction), and its
  standard deviation over windows beside its standard deviation over channels.

    python benchmarks/resampler_reconstruction.py --run demo_out/runs/stage2 \\
        --encoder-cache demo_out/cache/encoder --data demo_out/datasets/navsim
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_data.latent_cache import LatentCache
from dawn_data.windows import find_windows
from dawn_model.serialization import load_model
from dawn_model.train.checkpoint import EXTRA_FILE, MODEL_FILE, read_tensors, resolve_checkpoint
from dawn_model.train.stage2 import ResamplerObjective

PCA_CODES = (16, 64, 256)


def _r2(pred: np.ndarray, target: np.ndarray, mean: np.ndarray) -> float:
    return float(1.0 - ((pred - target) ** 2).sum() / ((target - mean) ** 2).sum())


def _top_share(x: np.ndarray) -> float:
    """Share of the across-row variance of x (n, d) in its first principal component."""
    centred = x - x.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return float(s[0] ** 2 / (s**2).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="a stage-2 run or one of its checkpoints")
    ap.add_argument("--encoder-cache", type=Path, required=True, help="the encoder-level latent cache")
    ap.add_argument("--data", type=Path, required=True, help="the dataset (for the windows' splits)")
    ap.add_argument("--history", type=int, default=4, help="context frames of the cache's window index")
    ap.add_argument("--future", type=int, default=12, help="future frames of the cache's window index")
    ap.add_argument("--batch", type=int, default=64, help="windows encoded at once")
    args = ap.parse_args()

    checkpoint = resolve_checkpoint(args.run)
    model = load_model(checkpoint / MODEL_FILE).eval()
    objective = ResamplerObjective(model)
    objective.load_stage_modules(read_tensors(checkpoint, EXTRA_FILE))
    decoder = objective.decoder.eval()

    windows, _ = find_windows(Dataset(args.data), args.history, args.future)
    cache = LatentCache(args.encoder_cache)
    dense: dict[str, np.ndarray] = {}
    z: dict[str, np.ndarray] = {}
    rec: dict[str, np.ndarray] = {}
    for split in ("train", "test"):
        ids = windows.filter(windows["split"] == split)["window_id"].to_list()
        if not ids:
            continue
        x = cache.read("dense", cache.positions_of(ids))  # (n, N, D) float32
        zs, rs = [], []
        with torch.no_grad():
            for start in range(0, len(ids), args.batch):
                batch = torch.from_numpy(x[start : start + args.batch])
                zb = model.resampler.encode(batch)
                zs.append(zb.numpy())
                rs.append(decoder(zb).numpy())
        dense[split], z[split], rec[split] = x, np.concatenate(zs), np.concatenate(rs)
    if "train" not in dense:
        raise SystemExit(f"{args.data}: no training windows to take the mean window from")

    flat_train = dense["train"].reshape(len(dense["train"]), -1)
    mean = flat_train.mean(axis=0)
    _, _, vt = np.linalg.svd(flat_train - mean, full_matrices=False)
    width = z["train"].shape[1] * z["train"].shape[2]
    print(f"run {args.run}: z is {z['train'].shape[1]} x {z['train'].shape[2]} = {width} numbers per window")
    print("\n| split | windows | R^2 of z | " + " | ".join(f"R^2, {k} PCs" for k in PCA_CODES) + " |")
    print("|---|---:|---:|" + "---:|" * len(PCA_CODES))
    for split, x in dense.items():
        flat = x.reshape(len(x), -1)
        cells = [_r2(rec[split].reshape(len(x), -1), flat, mean)]
        for k in PCA_CODES:
            basis = vt[:k]
            cells.append(_r2((flat - mean) @ basis.T @ basis + mean, flat, mean))
        print(f"| {split} | {len(x)} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    zz = np.concatenate(list(z.values())).reshape(-1, width)
    tokens = np.concatenate(list(dense.values())).reshape(len(zz), -1)
    print(
        f"\nz over all windows: first principal component {_top_share(zz):.1%} of its variance; std over "
        f"windows {zz.std(axis=0).mean():.3f}, over channels {zz.std(axis=1).mean():.3f}"
    )
    print(f"dense tokens: first principal component {_top_share(tokens):.1%} of their variance")


if __name__ == "__main__":
    main()
