#!/usr/bin/env bash
# Check `dawn-data export lerobot` against the real LeRobot, in an environment of its own.
#
#   scripts/check_lerobot.sh [WORKDIR]        (default WORKDIR: build/lerobot-check)
#
# For every source format (nuscenes, navsim, covla, drivingdojo, mcap) it writes a synthetic corpus,
# converts and indexes it, exports it as a LeRobot dataset, then loads the export with lerobot's
# LeRobotDataset (pyav and, where the system's FFmpeg libraries let it load, torchcodec) and compares
# every frame, pose, action, task and video frame with the unified dataset; it also checks the export's
# files against what LeRobot's own writer records, and reads the dataset cards with `datasets`.
# torchcodec (LeRobot's default decoder) loads only where the system has FFmpeg's shared libraries
# (Debian: apt-get install libavcodec-dev libavformat-dev libavutil-dev ...); without them the script
# says so and checks the pyav decoder alone.
#
# lerobot cannot share this project's environment (it needs Python >= 3.12, numpy >= 2 and its own
# torch), so it lives in LEROBOT_VENV (default build/lerobot-venv), built on first use from a Python
# >= 3.12 (LEROBOT_PYTHON, else python3.13 / python3.12 on PATH, else pyenv's), with the tested pins of
# scripts/check_lerobot.constraints.txt. That first build downloads torch with its CUDA libraries from
# PyPI: several GB. Needs `make install` first.
set -euo pipefail
cd "$(dirname "$0")/.."

LEROBOT_VERSION=${LEROBOT_VERSION:-0.7.1}
VENV=${LEROBOT_VENV:-build/lerobot-venv}
WORK=${1:-build/lerobot-check}
DAWN_DATA=.venv/bin/dawn-data
SOURCES=(nuscenes navsim covla drivingdojo mcap)

[ -x "$DAWN_DATA" ] || { echo "error: $DAWN_DATA missing; run make install first" >&2; exit 1; }

find_python() {
    local candidates=()
    [ -n "${LEROBOT_PYTHON:-}" ] && candidates+=("$LEROBOT_PYTHON")
    candidates+=(python3.13 python3.12)
    if command -v pyenv >/dev/null 2>&1; then
        for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.1[2-9]' | sort -rV); do
            candidates+=("$(pyenv root)/versions/$v/bin/python3")
        done
    fi
    for p in "${candidates[@]}"; do
        if "$p" -c 'import sys; sys.exit(sys.version_info < (3, 12))' >/dev/null 2>&1; then
            echo "$p"
            return 0
        fi
    done
    return 1
}

if ! "$VENV/bin/python" -c "import lerobot, sys; sys.exit(lerobot.__version__ != '$LEROBOT_VERSION')" 2>/dev/null; then
    PY=$(find_python) || { echo "error: lerobot needs a Python >= 3.12; set LEROBOT_PYTHON" >&2; exit 1; }
    echo "building $VENV with $("$PY" --version) and lerobot[dataset]==$LEROBOT_VERSION ..."
    start=$(date +%s)
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -c scripts/check_lerobot.constraints.txt "lerobot[dataset]==$LEROBOT_VERSION"
    echo "built $VENV in $(( $(date +%s) - start )) s ($(du -sh "$VENV" | cut -f1))"
else
    echo "using $VENV (lerobot $LEROBOT_VERSION)"
fi

rm -rf "$WORK"
mkdir -p "$WORK"
pairs=()
start=$(date +%s)
for source in "${SOURCES[@]}"; do
    "$DAWN_DATA" synth "$source" --out "$WORK/raw/$source" --logs 2 --seconds 8 --seed 1 >/dev/null
    "$DAWN_DATA" convert "$source" --src "$WORK/raw/$source" --out "$WORK/unified/$source" 2>/dev/null >/dev/null
    "$DAWN_DATA" index "$WORK/unified/$source" --history 4 --future 4 >/dev/null
    "$DAWN_DATA" validate "$WORK/unified/$source" >/dev/null
    "$DAWN_DATA" export lerobot "$WORK/unified/$source" --out "$WORK/lerobot/$source" 2>/dev/null
    pairs+=("$WORK/unified/$source" "$WORK/lerobot/$source")
done
echo "wrote ${#SOURCES[@]} synthetic corpora, converted and exported them in $(( $(date +%s) - start )) s"
start=$(date +%s)
status=0
"$VENV/bin/python" scripts/check_lerobot.py "${pairs[@]}" 2> >(grep -v -e '^Svt\[' -e 'it/s\]' -e 'examples/s\]' -e 'moov atom' >&2) || status=$?
echo "compared in $(( $(date +%s) - start )) s"
exit $status
