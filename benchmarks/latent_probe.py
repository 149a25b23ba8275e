"""Does the latent world hold what only the image shows? Probes of what each stage hands the planner.

DAWN's planner reads the camera only through the resampler's latent tokens z (stage 4 trains on the
resampler cache). If z does not hold a light's phase or a pedestrian at the kerb, no training of the
predictor or the denoiser can make DAWN react to them. This script fits the same L2-regularised
logistic regression to several inputs of the same windows and prints how well each predicts facts at
the anchor that a camera-free planner cannot see:

* `light stops`: the nearest stop line ahead (within 60 m) shows red, amber or a flashing green
  (windows with such a light only), against green;
* `pedestrian`: a pedestrian ahead within 40 m, less than 12 m to the side;
* `stopped car`: a vehicle standing in the ego lane within 60 m ahead;
* `brakes`: the recorded ego speed 3 s after the anchor is below 70 % of the anchor's (ego moving
  faster than 2 m/s): the planning outcome the three facts above decide.

The labels are read from the recorded boxes, lights and speeds (eval/privileged.py); the inputs are
only what the anchor may know. Inputs, each probed alone:

* `ego status`: the ego-status MLP's inputs (velocity, acceleration, yaw rate, command, past poses):
  the control, what a planner without a camera has;
* `pixels`: the anchor frame, area-averaged to 64x32 RGB (a linear read of the image itself);
* `encoder tokens` (`--encoder-cache`): the stage-1 encoder's dense tokens of the context clip;
* `resampler z` (`--resampler-cache`, repeatable as NAME=PATH to compare models): the resampler's
  latent tokens, what the planner reads, alone and beside the ego status (what stage 4 is given);
* `pixels, CNN`: a small convolutional network trained on the anchor frames for each label (the
  reference: the fact is in the picture for a reader that learns where to look);
* `NAME, reader` (each cache, `--reader-epochs`): the same kind of learned reader on the cache's tokens,
  an MLP on every token with its place, then the maximum over tokens. A linear probe of a few principal
  components can miss a fact that a few tokens hold; this reader cannot miss it for that reason, so a
  cache that fails both does not carry the fact in a form a small network finds. Tokens are
  standardised per channel over all windows first (no label read);
* `ego status, reader` and `ego + z, reader`: an MLP of the same width on the ego status alone, and
  beside the reader of z: whether z tells a learned planner anything the ego's motion does not.

Every window is scored by a probe that never saw its log: 5 folds of whole logs over every split
(the caches' encoder and resampler were trained without these labels, so their test logs may train a
probe), the regularisation chosen inside each fold's training logs by a 3-fold inner
cross-validation. Inputs wider than 256 values are probed on their 256 principal components
(computed over all windows, no label read). Printed: balanced accuracy (mean of the two classes'
recalls; 0.50 is chance) and ROC AUC, with the number of positive / negative windows.

    python benchmarks/latent_probe.py --data demo_out/datasets/navsim \\
        --encoder-cache demo_out/cache/encoder --resampler-cache demo_out/cache/resampler
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch

from dawn_data.dataset import Dataset
from dawn_data.latent_cache import LatentCache
from dawn_model.eval.baselines import ego_status_features
from dawn_model.eval.privileged import SCENARIO_FEATURES, scenario_states
from dawn_model.eval.scenes import Scene, load_scenes, stack_scenes

HISTORY = 4
BRAKE_S = 3.0
LAMBDAS = (1e-3, 1e-2, 1e-1)
OUTER_FOLDS = 5
INNER_FOLDS = 3
PCA_DIMS = 256  # inputs with more dimensions are probed on their top principal components
PIXELS = (32, 64)  # height, width of the area-averaged anchor frame


def labels(scenes: list[Scene]) -> dict[str, np.ndarray]:
    """label name -> (B,) float array: 1, 0, or NaN where the window does not count for that label."""
    f = scenario_states(scenes)
    col = {k: f[:, i] for i, k in enumerate(SCENARIO_FEATURES)}
    near_light = (col["light_present"] > 0) & (col["light_distance"] < 60.0)
    stops = (col["light_red"] + col["light_flashing"] + col["light_amber"]) > 0
    out = {
        "light stops": np.where(near_light, stops.astype(float), np.nan),
        "pedestrian": ((col["pedestrian_present"] > 0) & (col["pedestrian_distance"] < 40.0)).astype(float),
        "stopped car": ((col["stopped_present"] > 0) & (col["stopped_distance"] < 60.0)).astype(float),
    }
    steps = int(round(BRAKE_S / scenes[0].dt))
    now = np.array([s.speeds[HISTORY - 1] for s in scenes])
    at = HISTORY - 1 + steps
    later = np.array([s.speeds[at] if len(s.speeds) > at else np.nan for s in scenes])
    moving = (now > 2.0) & np.isfinite(later)
    out["brakes"] = np.where(moving, (later < 0.7 * now).astype(float), np.nan)
    return out


def anchor_frames(ds: Dataset, scenes: list[Scene], before: int = 0) -> np.ndarray:
    """(B, 3, H, W) uint8 anchor frames at the dataset's size, or the frames ``before`` frames earlier
    (frames of the same clips)."""
    by_log: dict[str, list[int]] = {}
    for i, s in enumerate(scenes):
        by_log.setdefault(s.log_id, []).append(i)
    out = None
    for log_id, rows in by_log.items():
        frames = ds.read_video(log_id, [scenes[i].anchor_frame - before for i in rows]).transpose(0, 3, 1, 2)
        if out is None:
            out = np.zeros((len(scenes), *frames.shape[1:]), dtype=np.uint8)
        out[rows] = frames
    return out


def pixel_features(frames: np.ndarray) -> np.ndarray:
    """(B, 3 * 32 * 64) the anchor frames (B, 3, H, W) uint8, area-averaged, in [0, 1]."""
    h, w = PIXELS
    n, c, fh, fw = frames.shape
    small = frames.reshape(n, c, h, fh // h, w, fw // w).mean(axis=(3, 5), dtype=np.float32) / 255.0
    return small.reshape(n, -1)


class FrameCNN(torch.nn.Module):
    """A small convolutional reader of one frame: three strided convolutions, then the maximum over the
    image (a lamp or a pedestrian counts wherever it is), then one logit."""

    def __init__(self, width: int = 24) -> None:
        super().__init__()
        self.features = torch.nn.Sequential(
            torch.nn.Conv2d(3, width, 5, stride=2, padding=2),
            torch.nn.ReLU(),
            torch.nn.Conv2d(width, width, 3, stride=2, padding=1),
            torch.nn.ReLU(),
            torch.nn.Conv2d(width, width, 3, stride=1, padding=1),
            torch.nn.ReLU(),
        )
        self.head = torch.nn.Linear(width, 1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames (B, 3, H, W) uint8 -> (B,) logits."""
        x = self.features(frames.float() / 255.0)
        return self.head(x.amax(dim=(2, 3))).squeeze(1)


class TokenReader(torch.nn.Module):
    """A small learned reader of a token set (a cache's dense tokens or z), the CNN's counterpart: the
    same two-layer MLP on every token, with a learned embedding of the token's place, then the maximum
    over tokens (a fact held by a few tokens counts wherever they are), then one logit. Its inputs come
    standardised per channel (``standardise``): a per-token normalisation would hide how far one
    token stands out from the rest. With ``extra``
    > 0 it also reads a vector (the ego status) through an MLP of its own beside the pooled tokens;
    with ``num_tokens`` = 0 it reads that vector only (the ego-status control of the same capacity)."""

    def __init__(self, num_tokens: int, dim: int, extra: int = 0, width: int = 64) -> None:
        super().__init__()
        self.tokens = num_tokens > 0
        if self.tokens:
            self.inp = torch.nn.Linear(dim, width)
            self.place = torch.nn.Parameter(torch.randn(num_tokens, width) * 0.02)
            self.hidden = torch.nn.Linear(width, width)
        self.extra = None
        if extra:
            self.extra = torch.nn.Sequential(
                torch.nn.Linear(extra, width), torch.nn.ReLU(), torch.nn.Linear(width, width)
            )
        self.head = torch.nn.Linear(width * (int(self.tokens) + int(extra > 0)), 1)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        """tokens (B, N, D) when it reads tokens, then the vector (B, E) when ``extra`` -> (B,) logits."""
        parts = []
        if self.tokens:
            h = torch.relu(self.inp(inputs[0]) + self.place)
            parts.append(torch.relu(self.hidden(h)).amax(dim=1))
        if self.extra is not None:
            parts.append(torch.relu(self.extra(inputs[-1])))
        return self.head(torch.cat(parts, dim=1)).squeeze(1)


def standardise(x: np.ndarray) -> np.ndarray:
    """x (B, ..., C) scaled to zero mean and unit deviation per channel C over every window and token
    (no label is read, as for the principal components)."""
    axes = tuple(range(x.ndim - 1))
    return ((x - x.mean(axis=axes)) / (x.std(axis=axes) + 1e-6)).astype(np.float32)


def reader_out_of_fold(
    make: Callable[[], torch.nn.Module],
    xs: tuple[np.ndarray, ...],
    y: np.ndarray,
    groups: np.ndarray,
    epochs: int,
) -> np.ndarray:
    """Out-of-fold scores of a network (a FrameCNN or a TokenReader) reading the arrays ``xs`` of every
    window, trained on each outer fold's training logs for ``epochs`` epochs, classes weighted to
    balance (no tuning)."""
    score = np.full(len(y), np.nan)
    keep = np.flatnonzero(np.isfinite(y))
    outer = _folds(groups[keep], OUTER_FOLDS, 0)
    x_all = [torch.from_numpy(np.ascontiguousarray(x[keep])) for x in xs]
    y_all = torch.from_numpy(y[keep]).float()
    for k in range(OUTER_FOLDS):
        train, test = np.flatnonzero(outer != k), np.flatnonzero(outer == k)
        if len(np.unique(y[keep][train])) < 2:
            continue
        torch.manual_seed(k)
        net = make()
        opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
        pos = y_all[train].mean().clamp(1e-3, 1 - 1e-3)
        rng = np.random.default_rng(k)
        for _ in range(epochs):
            for batch in torch.from_numpy(rng.permutation(train)).split(32):
                yb = y_all[batch]
                weight = torch.where(yb > 0.5, 0.5 / pos, 0.5 / (1 - pos))
                logits = net(*[x[batch] for x in x_all])
                nll = torch.nn.functional.binary_cross_entropy_with_logits(logits, yb, reduction="none")
                opt.zero_grad()
                (weight * nll).mean().backward()
                opt.step()
        with torch.no_grad():
            test_batches = torch.from_numpy(test).split(64)
            score[keep[test]] = torch.cat([net(*[x[b] for x in x_all]) for b in test_batches]).numpy()
    return score


def cache_tokens(path: Path, scenes: list[Scene], name: str) -> np.ndarray:
    """(B, N, D) float32 tokens of the windows from a latent cache."""
    cache = LatentCache(path)
    return cache.read(name, cache.positions_of([s.window_id for s in scenes]))


def _fit(x: torch.Tensor, y: torch.Tensor, lam: float) -> torch.Tensor:
    """Weights (D + 1,) of an L2-regularised logistic regression, classes weighted to balance."""
    w = torch.zeros(x.shape[1] + 1, dtype=torch.float64, requires_grad=True)
    pos = y.mean().clamp(1e-3, 1 - 1e-3)
    weight = torch.where(y > 0.5, 0.5 / pos, 0.5 / (1 - pos))
    opt = torch.optim.LBFGS([w], lr=1.0, max_iter=200, history_size=20, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = x @ w[:-1] + w[-1]
        nll = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, reduction="none")
        loss = (weight * nll).mean()
        loss = loss + lam * (w[:-1] ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach()


def _scores(x: torch.Tensor, w: torch.Tensor) -> np.ndarray:
    return (x @ w[:-1] + w[-1]).numpy()


def balanced_accuracy(y: np.ndarray, score: np.ndarray) -> float:
    pred = score > 0
    pos, neg = y > 0.5, y < 0.5
    return 0.5 * (pred[pos].mean() + (~pred[neg]).mean())


def roc_auc(y: np.ndarray, score: np.ndarray) -> float:
    """Probability that a positive scores above a negative (ties count half)."""
    pos, neg = score[y > 0.5], score[y < 0.5]
    greater = (pos[:, None] > neg[None, :]).mean()
    ties = (pos[:, None] == neg[None, :]).mean()
    return float(greater + 0.5 * ties)


def reduce(x: np.ndarray, dims: int = PCA_DIMS) -> np.ndarray:
    """The top ``dims`` principal components of x (over all windows; no label is read)."""
    if x.shape[1] <= dims:
        return x
    centred = (x - x.mean(axis=0)).astype(np.float64)
    u, s, _ = np.linalg.svd(centred, full_matrices=False)
    return (u[:, :dims] * s[:dims]).astype(np.float32)


def _folds(groups: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """Fold number of every window, whole logs per fold."""
    logs = np.unique(groups)
    fold_of = {g: i % folds for i, g in enumerate(np.random.default_rng(seed).permutation(logs))}
    return np.array([fold_of[g] for g in groups])


def _fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, lam: float) -> np.ndarray:
    mean, std = x_train.mean(axis=0), x_train.std(axis=0) + 1e-6
    xt = torch.from_numpy((x_train - mean) / std).double()
    xe = torch.from_numpy((x_test - mean) / std).double()
    return _scores(xe, _fit(xt, torch.from_numpy(y_train).double(), lam))


def out_of_fold(x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Scores of every window from a probe that never saw its log; the regularisation chosen within each
    outer fold's training logs by an inner cross-validation. NaN where y is NaN."""
    score = np.full(len(y), np.nan)
    keep = np.isfinite(y)
    x, y, groups = x[keep], y[keep], groups[keep]
    outer = _folds(groups, OUTER_FOLDS, 0)
    out = np.full(len(y), np.nan)
    for k in range(OUTER_FOLDS):
        test, train = outer == k, outer != k
        if len(np.unique(y[train])) < 2:
            continue
        inner = _folds(groups[train], INNER_FOLDS, 1)
        best, best_lam = -1.0, LAMBDAS[0]
        for lam in LAMBDAS:
            accs = []
            for j in range(INNER_FOLDS):
                val = inner == j
                yv, yf = y[train][val], y[train][~val]
                if len(np.unique(yv)) < 2 or len(np.unique(yf)) < 2:
                    continue
                accs.append(balanced_accuracy(yv, _fit_predict(x[train][~val], yf, x[train][val], lam)))
            if accs and np.mean(accs) > best:
                best, best_lam = float(np.mean(accs)), lam
        out[test] = _fit_predict(x[train], y[train], x[test], best_lam)
    score[keep] = out
    return score


def _named(spec: str, default: str) -> tuple[str, Path]:
    name, sep, path = spec.partition("=")
    return (name, Path(path)) if sep else (default, Path(spec))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="the converted scenario dataset")
    ap.add_argument(
        "--encoder-cache", action="append", default=[], help="encoder-level latent cache, [NAME=]PATH"
    )
    ap.add_argument(
        "--resampler-cache", action="append", default=[], help="resampler-level latent cache, [NAME=]PATH"
    )
    ap.add_argument("--future", type=int, default=12, help="future frames of the caches' window index")
    ap.add_argument(
        "--cnn-epochs",
        type=int,
        default=8,
        help="epochs of the small CNN trained on the anchor frames per fold (0: leave that reader out)",
    )
    ap.add_argument(
        "--reader-epochs",
        type=int,
        default=8,
        help="epochs of the learned token reader of each cache per fold (0: linear probes of caches only)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ds = Dataset(args.data)
    scenes = load_scenes(ds, history=HISTORY, future=args.future)
    ego = ego_status_features(stack_scenes(scenes))
    frames = anchor_frames(ds, scenes)  # read once: the pixels' probe and the CNN both read them
    linear = {"ego status": ego, "pixels": pixel_features(frames)}
    learned: dict[str, tuple[Callable[[], torch.nn.Module], tuple[np.ndarray, ...], int]] = {}
    if args.reader_epochs:
        ego_in = standardise(ego)
        ego_reader = partial(TokenReader, 0, 0, ego.shape[1])
        learned["ego status, reader"] = (ego_reader, (ego_in,), args.reader_epochs)
    caches = [(*_named(spec, "encoder tokens"), "dense") for spec in args.encoder_cache]
    caches += [(*_named(spec, "resampler z"), "z") for spec in args.resampler_cache]
    for name, path, array in caches:
        tokens = cache_tokens(path, scenes, array)
        linear[name] = tokens.reshape(len(scenes), -1)
        if array == "z":
            linear[f"ego + {name}"] = np.concatenate([ego, linear[name]], axis=1)
        if args.reader_epochs:
            n, d = tokens.shape[1:]
            tokens = standardise(tokens)
            learned[f"{name}, reader"] = (partial(TokenReader, n, d), (tokens,), args.reader_epochs)
            if array == "z":
                reader = partial(TokenReader, n, d, ego.shape[1])
                learned[f"ego + {name}, reader"] = (reader, (tokens, ego_in), args.reader_epochs)
    if args.cnn_epochs:
        learned[f"pixels, CNN ({args.cnn_epochs} epochs)"] = (FrameCNN, (frames,), args.cnn_epochs)
    dims = ", ".join(f"{k} {v.shape[1]}" for k, v in linear.items())
    linear = {k: reduce(v) for k, v in linear.items()}
    y = labels(scenes)
    groups = np.array([s.log_id for s in scenes])

    print(f"dataset {args.data}: {len(scenes)} windows of {len(np.unique(groups))} logs")
    print(
        f"\nbalanced accuracy / ROC AUC out of fold ({OUTER_FOLDS} folds of whole logs; 0.50 is chance):"
        f" logistic regression on at most {PCA_DIMS} principal components, then the learned readers:\n"
    )
    readers = list(linear) + list(learned)
    print("| label | windows (+ / -) | " + " | ".join(readers) + " |")
    print("|---|---:|" + "---:|" * len(readers))
    for name, yy in y.items():
        counts = f"{int(np.nansum(yy))} / {int(np.sum(yy == 0))}"
        scores = [out_of_fold(x, yy, groups) for x in linear.values()]
        scores += [reader_out_of_fold(make, xs, yy, groups, epochs) for make, xs, epochs in learned.values()]
        cells = []
        for score in scores:
            keep = np.isfinite(score)
            yk, sk = yy[keep], score[keep]
            cells.append(f"{balanced_accuracy(yk, sk):.2f} / {roc_auc(yk, sk):.2f}")
        print(f"| {name} | {counts} | " + " | ".join(cells) + " |", flush=True)
    print(f"\ninput dimensions: {dims}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
