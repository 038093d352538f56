#!/usr/bin/env bash
# Training run 4 (issue 19): the bundled DDL-MVS model fine-tuned end to end
# (`ddlmvs train --full`: FeatureNet, the three PatchMatch stages and the head) on
# the 11 Middlebury training scenes of training/middlebury_split.sh; the 5
# held-out scenes are never trained on. Resumes from its checkpoints when run again.
#   BIN=PATH  a binary built before (a long run keeps its own copy while the tree is rebuilt)
#   STEPS=N   where to stop (default 3000)
set -euo pipefail
cd "$(dirname "$0")/../.."
source scripts/env.sh
ensure_lavapipe
source training/middlebury_split.sh
if [ -z "${BIN:-}" ]; then
    cargo build --release --locked
    BIN=./target/release/ddlmvs
fi
OUT=training/run4
resume=()
if ls "$OUT"/ckpt_*.safetensors >/dev/null 2>&1; then resume=(--resume "$OUT"); fi
# shellcheck disable=SC2086 # REAL is a list of folders
"$BIN" train --full --real $REAL --weights assets/weights/ddlmvs.safetensors --out "$OUT" \
    --steps "${STEPS:-3000}" --batch 2 --crop 128x160 --src-views 4 --lr 1e-4 --lr-milestones 2000,2600 \
    --seed 4 --checkpoint-every 50 --keep-checkpoints 1 "${resume[@]}"
