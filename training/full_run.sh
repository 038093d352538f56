#!/usr/bin/env bash
# The end-to-end training runs of issue 19 (training/run4 to run7 call it from
# their command.sh): the bundled DDL-MVS model fine-tuned with
# `ddlmvs train --full --freeze $FREEZE` on the 11 Middlebury training scenes of
# training/middlebury_split.sh and, with SYNTH=N, N synthetic scenes
# (`synth --seed 1..N --views 8 --size 640x480 --lighting`, run 1's first N;
# then half the crops come from each, --real-share 0.5). Batch 2, 128x160
# crops, 4 sources, lr 1e-4 halved after LR_MILESTONES. The 5 held-out
# Middlebury scenes and the synthetic seeds 1000 and up are never trained on.
# Resumes from the run's checkpoints when run again.
#   OUT (required), FREEZE (none), SYNTH (0), STEPS (1000), SEED (6), LR_MILESTONES (700,850)
#   BIN=PATH  a binary built before (a long run keeps its own copy while the tree is rebuilt)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
ensure_lavapipe
source training/middlebury_split.sh
if [ -z "${BIN:-}" ]; then
    cargo build --release --locked
    BIN=./target/release/ddlmvs
fi
synth=(); mix=()
for s in $(seq 1 "${SYNTH:-0}"); do
    d=data/train_synth/s$s
    if [ ! -f "$d/pair.txt" ]; then
        "$BIN" synth "$d" --seed "$s" --views 8 --size 640x480 --lighting >/dev/null
    fi
    synth+=("$d")
done
if [ ${#synth[@]} -gt 0 ]; then mix=(--real-share 0.5); fi
resume=()
if ls "$OUT"/ckpt_*.safetensors >/dev/null 2>&1; then resume=(--resume "$OUT"); fi
# shellcheck disable=SC2086 # REAL is a list of folders
"$BIN" train --full --freeze "${FREEZE:-none}" "${synth[@]}" --real $REAL "${mix[@]}" \
    --weights assets/weights/ddlmvs.safetensors --out "$OUT" \
    --steps "${STEPS:-1000}" --batch 2 --crop 128x160 --src-views 4 --lr 1e-4 \
    --lr-milestones "${LR_MILESTONES:-700,850}" --seed "${SEED:-6}" \
    --checkpoint-every 50 --keep-checkpoints 1 "${resume[@]}"
