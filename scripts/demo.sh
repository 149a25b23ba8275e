#!/usr/bin/env bash
# The whole DAWN pipeline on the embedded synthetic world, sized for 2 CPU cores; results in demo_out/.
#   data:  synth (NAVSIM + nuScenes formats) -> convert -> index -> validate -> info -> preview
#   model: stage 1 (video pretraining) -> encoder cache -> stage 2 (resampler) -> resampler cache
#          -> stage 3 (world predictor) -> stage 4 (joint world-action)
#   eval:  PDMS (re-implementation, NAVSIM v1.1) and nuScenes open-loop metrics beside the baselines, ablations, pictures
set -euo pipefail
OUT=${DEMO_OUT:-demo_out}
LOGS=${DEMO_LOGS:-60}
# the last TEST_LOGS logs are held out: 30 give every scenario family six test logs, where a quarter of
# 40 gave two and the per-family figures moved by tens of points with which two they were
TEST_LOGS=${DEMO_TEST_LOGS:-30}
SECONDS_PER_LOG=${DEMO_SECONDS:-20}
PIPELINE=${DEMO_PIPELINE:-pipelines/demo.toml}
WORKERS=${DEMO_WORKERS:-2}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
START=$(date +%s)
step() { printf '\n==> [%4ds] %s\n' "$(( $(date +%s) - START ))" "$*"; }

rm -rf "$OUT"
mkdir -p "$OUT"
DATA="$OUT/datasets/navsim"

# the scenario world: signalised stop lines, zebra crossings, hazard-light stopped cars and cut-ins, whose
# outcome only the camera shows (plain logs in between); DEMO_SCENARIOS= gives the plain world
SCENARIOS=${DEMO_SCENARIOS-all}
step "synthetic corpora: NAVSIM/OpenScene ($LOGS logs x ${SECONDS_PER_LOG} s, the last $TEST_LOGS held out) and nuScenes (4 logs), scenarios: ${SCENARIOS:-none}"
dawn-data synth navsim --out "$OUT/raw/navsim" --logs "$LOGS" --seconds "$SECONDS_PER_LOG" --seed 0 --scenarios "$SCENARIOS" \
  --workers "$WORKERS" -O test_logs="$TEST_LOGS"
dawn-data synth nuscenes --out "$OUT/raw/nuscenes" --logs 4 --seconds "$SECONDS_PER_LOG" --seed 1 --scenarios "$SCENARIOS" --workers "$WORKERS"

step "convert both to the unified dataset (2 Hz, 256x128 video for the CPU-sized model)"
dawn-data convert navsim --src "$OUT/raw/navsim" --out "$DATA" --size 256x128 --workers "$WORKERS"
dawn-data convert nuscenes --src "$OUT/raw/nuscenes" --out "$OUT/datasets/nuscenes" --workers "$WORKERS"

step "sliding windows (history 4, future 12), validation, summary and a preview"
for ds in "$DATA" "$OUT/datasets/nuscenes"; do
  dawn-data index "$ds" --history 4 --future 12 --stride 1
  dawn-data validate "$ds"
done
dawn-data info "$DATA" | tee "$OUT/dataset-info.txt"
log=$(python -c "import sys; from dawn_data.dataset import Dataset; print(Dataset(sys.argv[1]).log_ids[0])" "$OUT/datasets/nuscenes")
dawn-data preview "$OUT/datasets/nuscenes" --log "$log" --out "$OUT/preview-nuscenes.png"

RUNS="$OUT/runs"
CACHE="$OUT/cache"
step "stage 1: V-JEPA 2-style video pretraining"
dawn-model train --stage 1 --pipeline "$PIPELINE" --data "$DATA" --out "$RUNS/stage1" --workers 1
step "encoder-level latent cache"
dawn-data cache-latents "$DATA" --checkpoint "$RUNS/stage1" --level encoder --out "$CACHE/encoder" --dtype fp32 --precision fp32
step "stage 2: auto-encoder resampler"
dawn-model train --stage 2 --pipeline "$PIPELINE" --data "$DATA" --cache "$CACHE/encoder" --out "$RUNS/stage2" --workers 0
step "resampler-level latent cache (z, z_target)"
dawn-data cache-latents "$DATA" --checkpoint "$RUNS/stage2" --level resampler --out "$CACHE/resampler" --dtype fp32 --precision fp32
step "stage 3: world predictor"
dawn-model train --stage 3 --pipeline "$PIPELINE" --data "$DATA" --cache "$CACHE/resampler" --out "$RUNS/stage3" --workers 0
step "stage 4: joint world-action training"
dawn-model train --stage 4 --pipeline "$PIPELINE" --data "$DATA" --cache "$CACHE/resampler" --init "$RUNS/stage3" --out "$RUNS/stage4" --workers 0
for s in 1 2 3 4; do dawn-model plot-run "$RUNS/stage$s" --out "$OUT/loss-stage$s.png"; done

step "evaluation on the held-out logs beside constant velocity, the ego-status MLP and the privileged MLP, overall and per scenario family"
dawn-model eval --checkpoint "$RUNS/stage4" --data "$DATA" --protocol navsim --out "$OUT/report-navsim"
dawn-model eval --checkpoint "$RUNS/stage4" --data "$DATA" --protocol nuscenes --collision geometric,uniad --out "$OUT/report-nuscenes"

step "ablations (rounds, rollout horizon, coupling) and pictures"
dawn-model ablate --checkpoint "$RUNS/stage4" --data "$DATA" --protocol navsim --out "$OUT/ablation" --limit 32
dawn-model visualize --checkpoint "$RUNS/stage4" --data "$DATA" --out "$OUT/pictures" --windows 6 --no-rounds-plot
# a held-out window approaching a red light: the fastest ego among the light windows whose anchor shows red
red=$(python - "$DATA" <<'EOF'
import sys

import polars as pl

from dawn_data.dataset import Dataset
from dawn_data.windows import find_windows

ds = Dataset(sys.argv[1])
windows, _ = find_windows(ds, 4, 12)
frames = ds.scan_frames().select(
    "log_id", pl.col("frame_index").alias("anchor_frame"), "scenario", "ego_vx", "traffic_lights"
).collect()
shows_red = pl.col("traffic_lights").list.eval(pl.element().struct.field("red")).list.any()
red = (
    windows.filter(pl.col("split") == "test")
    .join(frames, on=["log_id", "anchor_frame"])
    .filter((pl.col("scenario") == "light") & shows_red)
    .sort("ego_vx", descending=True)
)
print(red["window_id"][0] if red.height else "")
EOF
)
if [ -n "$red" ]; then
  dawn-model visualize --checkpoint "$RUNS/stage4" --data "$DATA" --out "$OUT/pictures/red-light" \
    --split test --window "$red" --no-rounds-plot
fi
cat "$OUT/report-navsim.md" "$OUT/report-nuscenes.md" "$OUT/ablation/ablation.md" > "$OUT/report.md"
step "done: $OUT/report.md, $OUT/pictures/, $OUT/ablation/rounds.png"
