"""Writing the synthetic world: seconds per corpus with one and with several workers.

Writes the same corpus once per worker count (`dawn-data synth FORMAT --workers N`, the writer
called directly) into a temporary folder, checks that every run wrote the same bytes, and prints
wall seconds, logs per second and the speed-up over one worker, with the load average at the start
(rendering competes with whatever else the machine runs).

    python benchmarks/synth.py [--formats navsim nuscenes] [--logs 40] [--seconds 20]
        [--scenarios all] [--workers 1 2]

The defaults are the demo's NAVSIM corpus (40 scenario logs of 20 s); its nuScenes corpus is 4 logs.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import time
from pathlib import Path

from dawn_data.synth import WRITERS, get_writer


def digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--formats", nargs="+", default=["navsim"], choices=sorted(WRITERS))
    ap.add_argument("--logs", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--scenarios", default="all")
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    args = ap.parse_args()
    print(f"{os.cpu_count()} CPUs; load average at start {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"corpus: {args.logs} logs of {args.seconds:g} s, scenarios {args.scenarios or 'none'}")
    print("| format | workers | seconds | logs/s | speed-up |")
    print("|---|---:|---:|---:|---:|")
    for fmt in args.formats:
        writer = get_writer(fmt)
        base, first = None, None
        for n in args.workers:
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "corpus"
                start = time.perf_counter()
                writer(out, logs=args.logs, seconds=args.seconds, seed=0, scenarios=args.scenarios, workers=n)
                seconds = time.perf_counter() - start
                h = digest(out)
            if first is None:
                first, base = h, seconds
            elif h != first:
                raise SystemExit(f"{fmt}: {n} workers wrote other bytes than {args.workers[0]}")
            print(f"| {fmt} | {n} | {seconds:.1f} | {args.logs / seconds:.2f} | {base / seconds:.2f}x |")
    print(f"load average at end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
