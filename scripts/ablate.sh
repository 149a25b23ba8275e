#!/usr/bin/env bash
# The seed's ablation tables at demo scale, every row a model trained for it (`dawn-model ablate --train`):
# components, rounds 1-6, rollout horizon 0-4 s with and without interaction, coupling directions,
# resampler tokens 16 vs 64. Reuses `make demo`'s dataset and stage 1-3 checkpoints (and runs the demo
# first when they are missing); results in demo_out/ablation-trained/ (ablation.md, ablation.json, rounds.png).
set -euo pipefail
OUT=${DEMO_OUT:-demo_out}
PIPELINE=${DEMO_PIPELINE:-pipelines/demo.toml}
# stage-4 epochs of each of the 18 variants (the demo's own stage 4 trains 24), sized so that the run fits
# 45 minutes on 2 CPU cores after the demo (about 36 minutes: see the README); two variants train at a
# time, one thread each (these small models train faster that way than one at a time on two threads)
EPOCHS=${ABLATE_EPOCHS:-12}
JOBS=${ABLATE_JOBS:-2}
# ABLATE_SEEDS=0,1,2: every variant once per stage-4 training seed (tables of means and a spread table);
# ABLATE_TABLES=components,coupling: a subset of the tables (each seed costs about a full run's time)
EXTRA=()
if [ -n "${ABLATE_SEEDS:-}" ]; then EXTRA+=(--train-seeds "$ABLATE_SEEDS"); fi
if [ -n "${ABLATE_TABLES:-}" ]; then EXTRA+=(--tables "$ABLATE_TABLES"); fi
ABLATE_OUT=${ABLATE_OUT:-$OUT/ablation-trained}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
if [ ! -f "$OUT/runs/stage3/final/state.json" ]; then
  echo "==> $OUT has no stage-3 run: running the demo first"
  bash scripts/demo.sh
fi
START=$(date +%s)
dawn-model ablate --train --pipeline "$PIPELINE" --data "$OUT/datasets/navsim" --shared "$OUT" \
  --out "$ABLATE_OUT" --epochs "$EPOCHS" --jobs "$JOBS" "${EXTRA[@]}"
echo "==> trained ablations done in $(( $(date +%s) - START )) s: $ABLATE_OUT/ablation.md"
