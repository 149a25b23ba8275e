#!/usr/bin/env bash
# The paper pipeline's speed on one CUDA GPU, in one run: the card, `dawn-model bench` in bf16 (every
# component, each interactive round, the plan at K = 4 and at K = 0 and their ratio), and stage-4 training
# steps/s from the latent cache (benchmarks/train.py with an untrained stage-3 parent: step time does not
# depend on the weights; the cache is built on the GPU first).
#
#   bash benchmarks/gpu.sh                 # from the repository root, with the project installed
#   PIPELINE=pipelines/paper_navsim.toml BATCH=64 REPEATS=20 STEPS=10 bash benchmarks/gpu.sh
#
# Without a CUDA device it stops at once with one line on stderr and exit status 1.
set -euo pipefail
PIPELINE=${PIPELINE:-pipelines/paper_navsim.toml}
BATCH=${BATCH:-64}      # the paper pipeline's stage-4 batch per device
REPEATS=${REPEATS:-20}  # timed runs per bench measurement
STEPS=${STEPS:-10}      # timed stage-4 steps
LOGS=${LOGS:-4}         # synthetic logs of 20 s: 25 windows each, enough for one batch of 64 and more
PYTHON=${PYTHON:-python}

if ! "$PYTHON" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
  echo "benchmarks/gpu.sh: no CUDA device is available to torch (torch.cuda.is_available() is False); nothing was measured" >&2
  exit 1
fi

echo "== card"
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
fi
"$PYTHON" -c 'import torch; print("torch", torch.__version__, "CUDA", torch.version.cuda, "device:", torch.cuda.get_device_name(0))'

echo
echo "== dawn-model bench --pipeline $PIPELINE --device cuda --dtype bf16"
dawn-model bench --pipeline "$PIPELINE" --device cuda --dtype bf16 --repeats "$REPEATS"

echo
echo "== stage 4 from the latent cache (batch $BATCH, bf16 as the pipeline trains)"
"$PYTHON" benchmarks/train.py --pipeline "$PIPELINE" --device cuda --untrained-parent --only-cache \
  --no-loader --batch "$BATCH" --logs "$LOGS" --seconds 20 --steps "$STEPS" --repeats 1
