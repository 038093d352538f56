#!/usr/bin/env bash
# Trains the DDL head from nothing: synthetic training and held-out
# validation scenes, the backbone cache, training with validation, resuming
# from the checkpoints in OUT when there are any. Runs unchanged on a machine
# with a real GPU, only faster. Every stage is idempotent: re-running the
# script continues where it stopped. Needs nothing outside the repository
# (the backbone is the bundled PatchmatchNet weights).
#   bash scripts/train.sh            (environment variables below change the plan)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
ensure_lavapipe
# BIN=PATH: a binary built before (a long run keeps its own copy while the tree is rebuilt)
if [ -z "${BIN:-}" ]; then
    cargo build --release --locked
    BIN=./target/release/ddlmvs
fi
# WEIGHTS=FILE: another backbone than the bundled PatchmatchNet weights
weights=(); if [ -n "${WEIGHTS:-}" ]; then weights=(--weights "$WEIGHTS"); fi
DATA="${DATA:-data}"
OUT="${OUT:-runs/ddl}"
TRAIN_SEEDS="${TRAIN_SEEDS-$(seq -s ' ' 1 24)}"   # training scenes (seeds below 1000; "" for none)
VAL_SEEDS="${VAL_SEEDS-1000 1001}"                # held out: seeds 1000 and above are never trained on ("" for none)
SIZE="${SIZE:-640x480}"
VIEWS="${VIEWS:-8}"
STEPS="${STEPS:-5000}"
LR_MILESTONES="${LR_MILESTONES-4000,4600}"   # the learning rate halves after each ("" for none)
BATCH="${BATCH:-4}"
CROP="${CROP:-128x160}"
SEED="${SEED:-1}"
# Real photographs (issue 18): REAL="DIR..." scenes with ground truth for some
# views (the Middlebury layout), REAL_SHARE of the crops taken from them when
# synthetic seeds are given too (TRAIN_SEEDS="" trains on REAL alone), and
# VAL_REAL="DIR..." held-out real scenes added to the validation.
REAL="${REAL:-}"
REAL_SHARE="${REAL_SHARE:-0.5}"
VAL_REAL="${VAL_REAL:-}"
# TRAIN_ARGS="...": further `ddlmvs train` options (e.g. the loss's
# --edge-pos-weight and --surface-weight), passed as they are
read -r -a extra <<< "${TRAIN_ARGS:-}"

# Synthetic scenes with the statistics of photographs (issue 18):
# SYNTH_TEXTURES=DIR textures the primitives with crops of the photos in DIR
# (`ddlmvs synth --textures`); SYNTH_ARGS="..." further `ddlmvs synth` options
# (e.g. --photometric --shared-crop 0.3). A scene folder rendered with other
# options (its synth_args.txt differs; none = the plain options) is rendered again.
SYNTH_TEXTURES="${SYNTH_TEXTURES:-}"
read -r -a synth_extra <<< "${SYNTH_ARGS:-}"
if [ -n "$SYNTH_TEXTURES" ]; then synth_extra+=(--textures "$SYNTH_TEXTURES"); fi
scene() { # seed folder
    local args="--seed $1 --views $VIEWS --size $SIZE --lighting ${synth_extra[*]}"
    local had="--seed $1 --views $VIEWS --size $SIZE --lighting " # folders from before synth_args.txt
    if [ -f "$2/synth_args.txt" ]; then had="$(cat "$2/synth_args.txt")"; fi
    if [ ! -f "$2/pair.txt" ] || [ "$had" != "$args" ]; then
        "$BIN" synth "$2" --seed "$1" --views "$VIEWS" --size "$SIZE" --lighting "${synth_extra[@]}"
        printf '%s' "$args" > "$2/synth_args.txt"
    fi
}
train_dirs=(); val_dirs=()
for s in $TRAIN_SEEDS; do
    if [ "$s" -ge 1000 ]; then echo "seed $s is in the held-out range (>= 1000)"; exit 2; fi
    scene "$s" "$DATA/train/s$s"; train_dirs+=("$DATA/train/s$s")
done
for s in $VAL_SEEDS; do scene "$s" "$DATA/val/s$s"; val_dirs+=("$DATA/val/s$s"); done
real=(); for d in $REAL; do real+=("$d"); done
for d in $VAL_REAL; do val_dirs+=("$d"); done
if [ ${#real[@]} -gt 0 ]; then real=(--real "${real[@]}" --real-share "$REAL_SHARE"); fi

resume=()
if ls "$OUT"/ckpt_*.safetensors >/dev/null 2>&1; then resume=(--resume "$OUT"); fi
"$BIN" train "${train_dirs[@]}" "${real[@]}" --val "${val_dirs[@]}" "${weights[@]}" --out "$OUT" \
    --steps "$STEPS" ${LR_MILESTONES:+--lr-milestones "$LR_MILESTONES"} --batch "$BATCH" --crop "$CROP" --seed "$SEED" \
    --val-every "${VAL_EVERY:-1000}" --checkpoint-every "${CKPT_EVERY:-100}" --lr "${LR:-1e-3}" "${resume[@]}" "${extra[@]}"
echo "trained weights: $OUT/ddlmvs.safetensors; curve: $OUT/loss_curve.png; validation: $OUT/metrics.jsonl"
