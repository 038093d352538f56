#!/usr/bin/env bash
# Training run 3 (issue 18): run 2 (the bundled head) fine-tuned further with two loss terms
# beyond the paper (edge factor 5 on depth-edge pixels, other-surface NLL 0.5), same
# 11 Middlebury scenes; 5 more held out for validation. Resumes when run again.
set -euo pipefail
cd "$(dirname "$0")/../.."
M=../shared/data/middlebury
TRAIN_SEEDS="" VAL_SEEDS="" \
REAL="$M/Baby1 $M/Books $M/Bowling2 $M/Cloth1 $M/Cloth2 $M/Lampshade2 $M/Midd1 $M/Monopoly $M/Plastic $M/Rocks2 $M/Wood1" \
VAL_REAL="$M/Baby3 $M/Cloth4 $M/Dolls $M/Lampshade1 $M/Wood2" \
WEIGHTS=assets/weights/ddlmvs.safetensors OUT=training/run3 \
STEPS="${STEPS:-1000}" LR=2e-4 LR_MILESTONES=700 SEED=3 VAL_EVERY=200 CKPT_EVERY=50 \
TRAIN_ARGS="--edge-pos-weight 5 --surface-weight 0.5" \
bash scripts/train.sh
