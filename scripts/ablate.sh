#!/usr/bin/env bash
# The seed's ablation tables at demo scale, every row a model trained for it (`dawn-model ablate --train`):
# components, rounds 1-6, rollout horizon 0-4 s with and without interaction, coupling directions,
# resampler tokens 16 vs 64. Reuses `make demo`'s dataset and stage 1-3 checkpoints (and runs the demo
# first when they are missing); results in demo_out/ablation-trained/ (ablation.md, ablation.json, rounds.png).
set -euo pipefail
OUT=${DEMO_OUT:-demo_out}
PIPELINE=${DEMO_PIPELINE:-pipelines/demo.toml}
# stage-4 epochs of each of the 18 variants: sized so that the whole run fits 45 minutes on 2 CPU cores
EPOCHS=${ABLATE_EPOCHS:-6}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
if [ ! -f "$OUT/runs/stage3/final/state.json" ]; then
  echo "==> $OUT has no stage-3 run: running the demo first"
  bash scripts/demo.sh
fi
START=$(date +%s)
dawn-model ablate --train --pipeline "$PIPELINE" --data "$OUT/datasets/navsim" --shared "$OUT" \
  --out "$OUT/ablation-trained" --epochs "$EPOCHS"
echo "==> trained ablations done in $(( $(date +%s) - START )) s: $OUT/ablation-trained/ablation.md"
