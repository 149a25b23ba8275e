"""Conversion throughput and memory per source, with 1 and 2 workers, against the strong bare loop.

The bare loop is the one-process limit of conversion, with one worker's library threads: the frames
conversion keeps, decoded by the source's own loader the way conversion decodes them (JPEGs at the
smallest libjpeg scale that covers the resize: `dawn_data.image.cover_frame`), resized and encoded
with the converter's own encoder settings, in one process, timing nothing else: no index loading,
metadata, Parquet or maps. `1w/bare` is conversion with one worker over that loop; `2w/1w` the
two-worker speedup; `1w cores` the cores one worker keeps busy (CPU / wall: its decoders' and
OpenCV's threads use a second one); `2w bound` = 2 x wall(1w) / CPU(2w), the most two workers
could gain on two idle cores.

Every run is a fresh Python process (libraries imported before the clock starts, the source's
index and caches not loaded), so each pays what a `dawn-data convert` run pays, worker start-up
included. Each configuration has a timed run and a memory run (per `--repeat`), and the
configurations take turns. The timed run is left alone: its `CPU s` is what the process and its
workers (reaped when the pool shuts down) report of themselves. The memory run has its process
tree (converting process, workers) sampled every 50 ms from /proc: `PSS` is the peak total
proportional set size (a shared page split between the processes that map it: the memory the
tree occupies); `RSS` the peak plain sum of resident sizes, which counts every shared library
once per process. The sampling is kept out of the timed runs because it is not free: reading each
process's /proc/PID/smaps_rollup every 50 ms costs about a tenth of a core per sampled process,
taken from a two-worker run's two busy cores but from the idle second core of a one-worker run,
so that timing it understated two workers' speedup. Wall-clock rates depend on what else the
machine runs: the load average at the runs' start is printed beside them, and CPU
seconds are the figures to compare on a busy machine.

    python benchmarks/convert.py [--sources nuscenes navsim] [--logs 8] [--seconds 20]
        [--image-size 1600x900] [--profile]

`--image-size` writes the synthetic corpora at that camera size (sources whose writer takes one;
NAVSIM's is fixed at 960x540), e.g. nuScenes' real 1600x900, where the reduced decode applies
(the default sizes are half or a quarter of the real cameras': no libjpeg scale covers 512x288).
`--profile` adds a per-phase breakdown of one in-process, one-worker conversion per source;
`--repeat N` runs every configuration N times and prints medians (for a busy machine), and beside
them the medians of each turn's own ratios (`paired`), which a drift between turns does not tip.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

# A spawned worker re-imports its parent's main module: `dawn-data convert`'s workers import the command
# line module, so this script (the main module of every measured run) imports it too, and its workers
# start as the command's do.
import dawn_data.cli  # noqa: F401

SAMPLE_S = 0.05
# Libraries a source's reader imports lazily: a per-process constant, imported before the clock.
WARM_IMPORTS = {
    "nuscenes": ["nuscenes.nuscenes", "nuscenes.map_expansion.map_api", "nuscenes.can_bus.can_bus_api"],
}


# ---------------------------------------------------------------------------------------------
# Measured runs (each in a child process)


def _warm_imports(source: str) -> None:
    import importlib

    import pyarrow.compute  # noqa: F401 - the dataset writer's, imported when it publishes

    from dawn_data import convert  # noqa: F401
    from dawn_data.sources import SOURCES

    importlib.import_module(SOURCES[source].partition(":")[0])
    for module in WARM_IMPORTS.get(source, []):
        importlib.import_module(module)


def _children_cpu_s() -> float:
    """CPU seconds of this process's reaped children (conversion workers, once their pool shut down)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_convert(source: str, src: str, out: str, workers: int, size: tuple[int, int]) -> dict:
    from dawn_data.convert import ConvertOptions, convert

    opts = ConvertOptions(width=size[0], height=size[1])
    c0, k0, t0 = time.process_time(), _children_cpu_s(), time.perf_counter()
    summary = convert(source, Path(src), Path(out), options=opts, workers=workers)
    return {
        "seconds": time.perf_counter() - t0,
        "cpu_self": time.process_time() - c0,
        "cpu_children": _children_cpu_s() - k0,
        "frames": summary.frames,
    }


def run_bare(source: str, src: str, out: str, workers: int, size: tuple[int, int]) -> dict:
    """Decode (as conversion does) + resize + encode the frames conversion keeps; nothing else timed."""
    from dawn_data.convert import ConvertOptions, select_frames
    from dawn_data.image import cover_frame
    from dawn_data.sources import get_source
    from dawn_data.video import VideoWriter

    opts = ConvertOptions(width=size[0], height=size[1])
    reader = get_source(source)(Path(src))
    n, seconds, cpu = 0, 0.0, 0.0
    Path(out).mkdir(parents=True, exist_ok=True)
    for k, log in enumerate(reader.list_logs()):
        frames, _ = select_frames(reader.read_log(log), opts)
        c0, t0 = time.process_time(), time.perf_counter()
        with VideoWriter(Path(out) / f"{k}.mp4", opts.fps, opts.width, opts.height) as w:
            for f in frames:
                w.write(cover_frame(f.image, opts.width, opts.height))
        seconds += time.perf_counter() - t0
        cpu += time.process_time() - c0
        n += len(frames)
    return {"seconds": seconds, "cpu_self": cpu, "cpu_children": 0.0, "frames": n}


def child_main(spec: str) -> None:
    job = json.loads(spec)
    _warm_imports(job["source"])
    print("READY", flush=True)
    sys.stdin.readline()  # the sampler has the baseline: start
    fn = {"convert": run_convert, "bare": run_bare}[job["kind"]]
    result = fn(job["source"], job["src"], job["out"], job["workers"], tuple(job["size"]))
    print("RESULT " + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------------------------
# Process-tree sampling


def _tree(pid: int) -> list[int]:
    pids, stack = [], [pid]
    while stack:
        p = stack.pop()
        pids.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    stack.extend(int(c) for c in f.read().split())
        except OSError:
            continue
    return pids


def _memory_kib(pid: int) -> tuple[int, int]:
    rss = pss = 0
    with open(f"/proc/{pid}/smaps_rollup") as f:
        for line in f:
            if line.startswith("Rss:"):
                rss = int(line.split()[1])
            elif line.startswith("Pss:"):
                pss = int(line.split()[1])
    return rss, pss


class TreeSampler(threading.Thread):
    """Peak total RSS / PSS of a process tree."""

    def __init__(self, root: int) -> None:
        super().__init__(daemon=True)
        self.root, self.stop = root, threading.Event()
        self.peak_rss = self.peak_pss = 0
        self.processes = 1

    def sample(self) -> None:
        rss = pss = 0
        pids = _tree(self.root)
        self.processes = max(self.processes, len(pids))
        for pid in pids:
            try:
                r, p = _memory_kib(pid)
            except OSError:  # exited between listing and reading
                continue
            rss, pss = rss + r, pss + p
        self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)

    def run(self) -> None:
        while not self.stop.wait(SAMPLE_S):
            self.sample()


def measure(
    kind: str, source: str, src: Path, out: Path, workers: int, size: tuple[int, int], sample: bool
) -> dict:
    """One run in a fresh process: timed alone (`sample` False), or with its memory sampled (True)."""
    job = {"kind": kind, "source": source, "src": str(src), "out": str(out), "workers": workers, "size": size}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", json.dumps(job)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    if proc.stdout.readline().strip() != "READY":
        raise RuntimeError(f"{kind} run of {source} did not start")
    sampler = TreeSampler(proc.pid) if sample else None
    base = _memory_kib(proc.pid)
    load = os.getloadavg()[0]
    if sampler:
        sampler.start()
    proc.stdin.write("go\n")
    proc.stdin.flush()
    line = proc.stdout.readline()
    if sampler:
        sampler.sample()
        sampler.stop.set()
        sampler.join()
    proc.wait()
    if proc.returncode or not line.startswith("RESULT "):
        raise RuntimeError(f"{kind} run of {source} with {workers} worker(s) failed (exit {proc.returncode})")
    result = json.loads(line[len("RESULT ") :])
    result["cpu"] = result["cpu_self"] + result["cpu_children"]
    result.update(load=load, base_pss_mib=base[1] / 1024)
    if sampler:
        result.update(
            peak_rss_mib=sampler.peak_rss / 1024,
            peak_pss_mib=sampler.peak_pss / 1024,
            processes=sampler.processes,
        )
    return result


CONFIGURATIONS = {"1w": ("convert", 1), "2w": ("convert", 2), "bare": ("bare", 1)}


def median_runs(
    repeat: int, source: str, src: Path, out: Path, size
) -> tuple[dict[str, dict], dict[str, float], dict[str, list[float]]]:
    """Every configuration (one worker, two, the bare loop) `repeat` times timed and `repeat` times with
    its memory sampled, a fresh output folder each. The configurations take turns (1w, 2w, bare, 1w,
    ...), so that a machine that slows down or speeds up over the minutes weighs on each alike. Time and
    CPU figures are the timed runs' medians, memory figures the memory runs'.

    Also returns the paired ratios: 1w/bare and 2w/1w of each turn's timed runs (seconds apart), their
    median over the turns, and each turn's own. A drift of the machine between turns
    cancels in a pair, where it can tip a ratio of two medians taken from different turns; the spread
    of the turns' ratios is how far one run of the benchmark can be trusted."""
    timed: dict[str, list[dict]] = {name: [] for name in CONFIGURATIONS}
    sampled: dict[str, list[dict]] = {name: [] for name in CONFIGURATIONS}
    for k in range(max(1, repeat)):
        for runs, sample in ((timed, False), (sampled, True)):
            for name, (kind, workers) in CONFIGURATIONS.items():
                target = out / f"{name}-{'m' if sample else 't'}{k}"
                runs[name].append(measure(kind, source, src, target, workers, size, sample))
    result = {}
    for name in CONFIGURATIONS:
        row = {key: statistics.median(r[key] for r in timed[name]) for key in timed[name][0]}
        for key in ("peak_rss_mib", "peak_pss_mib", "processes"):
            row[key] = statistics.median(r[key] for r in sampled[name])
        row["sampled_seconds"] = statistics.median(r["seconds"] for r in sampled[name])
        result[name] = row
    one, two, bare = ([r["frames"] / r["seconds"] for r in timed[name]] for name in ("1w", "2w", "bare"))
    turns = {
        "1w/bare": [o / b for o, b in zip(one, bare, strict=True)],
        "2w/1w": [t / o for o, t in zip(one, two, strict=True)],
    }
    return result, {key: statistics.median(v) for key, v in turns.items()}, turns


# ---------------------------------------------------------------------------------------------
# Per-phase profile (in process)


def profile(source: str, src: Path, out: Path, size: tuple[int, int]) -> dict[str, float]:
    """CPU seconds per phase of one in-process, one-worker conversion (each phase wrapped in a timer)."""
    import dawn_data.convert as conv
    import dawn_data.image as image
    import dawn_data.jpeg as jpeg
    from dawn_data.sources import get_source
    from dawn_data.video import VideoWriter

    _warm_imports(source)
    spent: dict[str, float] = defaultdict(float)

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            t0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[name] += time.process_time() - t0

        return wrapper

    cls = get_source(source)
    saved = [
        (conv, "cover_frame"),
        (jpeg, "resize_cover"),
        (image, "resize_cover"),
        (conv, "write_table_atomic"),
        (conv, "write_json_atomic"),
        (VideoWriter, "write"),
        (VideoWriter, "close"),
        (cls, "read_log"),
        (cls, "list_logs"),
        (cls, "__init__"),
    ]
    originals = [getattr(obj, name) for obj, name in saved]
    names = ["decode+resize", "resize", "resize", "parquet", "parquet", "encode", "encode", "read_log"]
    names += ["index", "index"]
    for (obj, attr), fn, name in zip(saved, originals, names):
        setattr(obj, attr, timed(name, fn))
    try:
        t0 = time.process_time()
        summary = conv.convert(
            source, src, out, options=conv.ConvertOptions(width=size[0], height=size[1]), workers=1
        )
        total = time.process_time() - t0
    finally:
        for (obj, attr), fn in zip(saved, originals):
            setattr(obj, attr, fn)
    phases = {
        "index": spent["index"],
        "read_log": spent["read_log"],
        "decode": spent["decode+resize"] - spent["resize"],
        "resize": spent["resize"],
        "encode": spent["encode"],
        "parquet": spent["parquet"],
    }
    phases["other"] = total - sum(phases.values())
    phases["total"] = total
    phases["frames"] = summary.frames
    return phases


def worker_start_seconds() -> float:
    """Wall time from nothing to a conversion worker (started as conversion starts it) that has run a task."""
    code = (
        "import time, concurrent.futures as cf; from dawn_data import convert as c; t0 = time.perf_counter();"
        "p = c._start_pool(1); p.submit(int).result(); print(time.perf_counter() - t0); p.shutdown()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------


HEADER = (
    f"{'source':<11} {'frames':>6} | {'1 worker':>9} {'2 workers':>9} {'bare loop':>9} | {'1w/bare':>7} "
    f"{'2w/1w':>5} {'sampled':>7} | {'paired: 1w/bare':>15} {'2w/1w':>5} | "
    f"{'CPU s: 1w':>9} {'2w':>5} {'bare':>5} {'1w/bare':>7} {'1w cores':>8} {'2w bound':>8} | "
    f"{'PSS MiB: 1w':>11} {'2w':>5} {'2w/1w':>5} | {'RSS MiB: 1w':>11} {'2w':>5} | "
    f"{'MiB/1k fr':>9} {'load':>5}"
)


def row_text(
    source: str, one: dict, two: dict, bare: dict, paired: dict[str, float], mib_per_1k: float
) -> str:
    """One table row. `sampled` = 2w/1w of the memory runs, whose process trees were sampled as they ran;
    `paired` = the medians of each turn's own ratios (see `median_runs`); `1w cores` = CPU(1w) /
    wall(1w), the cores one worker already keeps busy (its codecs' threads and OpenCV's use a second
    one); `2w bound` = 2 x wall(1w) / CPU(2w): the most two workers could gain on two otherwise idle
    cores, which run the two-worker run's CPU time in no less than half of it."""
    r1, r2, rb = (run["frames"] / run["seconds"] for run in (one, two, bare))
    pss1, pss2 = one["peak_pss_mib"], two["peak_pss_mib"]
    load = max(run["load"] for run in (one, two, bare))
    sampled = one["sampled_seconds"] / two["sampled_seconds"]
    return (
        f"{source:<11} {int(one['frames']):>6} | {r1:>7.1f}/s {r2:>7.1f}/s {rb:>7.1f}/s | {r1 / rb:>7.2f} "
        f"{r2 / r1:>5.2f} {sampled:>7.2f} | {paired['1w/bare']:>15.2f} {paired['2w/1w']:>5.2f} | "
        f"{one['cpu']:>9.2f} {two['cpu']:>5.2f} {bare['cpu']:>5.2f} "
        f"{bare['cpu'] / one['cpu']:>7.2f} {one['cpu'] / one['seconds']:>8.2f} "
        f"{2 * one['seconds'] / two['cpu']:>8.2f} | "
        f"{pss1:>11.0f} {pss2:>5.0f} {pss2 / pss1:>5.2f} | {one['peak_rss_mib']:>11.0f} "
        f"{two['peak_rss_mib']:>5.0f} | {mib_per_1k:>9.2f} {load:>5.2f}"
    )


def turns_text(turns: dict[str, list[float]]) -> str:
    """The paired ratios of every turn, in the order they ran, and their range."""
    return "    per turn: " + "; ".join(
        f"{key} {' '.join(f'{v:.2f}' for v in values)} (range {max(values) - min(values):.2f})"
        for key, values in turns.items()
    )


def disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def write_corpus(
    source: str, out: Path, logs: int, seconds: float, image_size: tuple[int, int] | None
) -> str:
    """Write the synthetic corpus in a child process (its memory stays out of the measurements)."""
    kwargs = "" if image_size is None or source == "navsim" else f", image_size={tuple(image_size)!r}"
    code = (
        "from dawn_data.synth import get_writer;"
        f"get_writer({source!r})({str(out)!r}, logs={logs}, seconds={seconds}, seed=0{kwargs})"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    return "960x540 (fixed)" if source == "navsim" and image_size else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources", nargs="+", default=["nuscenes", "navsim"])
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--size", default="512x256", help="dataset frame size WIDTHxHEIGHT (default 512x256)")
    ap.add_argument(
        "--image-size", default=None, help="synthetic camera size WIDTHxHEIGHT (default: each writer's)"
    )
    ap.add_argument("--profile", action="store_true", help="also print a per-phase profile per source")
    ap.add_argument(
        "--repeat", type=int, default=1, help="runs per configuration; each figure is the median (default 1)"
    )
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child_main(args.child)
        return
    from dawn_data.convert import parse_size

    size = parse_size(args.size)
    image_size = parse_size(args.image_size) if args.image_size else None
    print(f"{os.cpu_count()} CPUs; load average at start {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(HEADER)
    profiles = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for source in args.sources:
            src = tmp / f"raw-{source}"
            note = write_corpus(source, src, args.logs, args.seconds, image_size)
            # Untimed warm-up: the first read of a corpus pays for cold file caches, not conversion.
            measure("convert", source, src, tmp / f"warm-{source}", 1, size, False)
            runs, paired, turns = median_runs(args.repeat, source, src, tmp / f"ds-{source}", size)
            mib = disk_bytes(tmp / f"ds-{source}" / "1w-t0") / runs["1w"]["frames"] * 1000 / 2**20
            print(
                row_text(source, runs["1w"], runs["2w"], runs["bare"], paired, mib) + f"  {note}", flush=True
            )
            if args.repeat > 1:
                print(turns_text(turns), flush=True)
            if args.profile:
                profiles[source] = profile(source, src, tmp / f"prof-{source}", size)
                profiles[source]["worker start"] = worker_start_seconds()
    print(f"load average at end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if profiles:
        print("\nper-phase profile, one worker in process (CPU seconds; `index` = source init + list_logs;")
        print("worker start = wall seconds until a conversion worker has run a task):")
        for source, phases in profiles.items():
            frames = phases.pop("frames")
            print(f"{source:<11} {frames:>4} frames  " + "  ".join(f"{k} {v:.2f}" for k, v in phases.items()))


if __name__ == "__main__":
    main()
