#!/usr/bin/env bash
# Training run 2 (issue 18): the bundled DDL head fine-tuned on real photographs,
# 11 Middlebury scenes; 5 more held out for validation. Resumes when run again.
set -euo pipefail
cd "$(dirname "$0")/../.."
M=../shared/data/middlebury
TRAIN_SEEDS="" VAL_SEEDS="" \
REAL="$M/Baby1 $M/Books $M/Bowling2 $M/Cloth1 $M/Cloth2 $M/Lampshade2 $M/Midd1 $M/Monopoly $M/Plastic $M/Rocks2 $M/Wood1" \
VAL_REAL="$M/Baby3 $M/Cloth4 $M/Dolls $M/Lampshade1 $M/Wood2" \
WEIGHTS=assets/weights/ddlmvs.safetensors OUT=training/run2 \
STEPS="${STEPS:-3000}" LR=2e-4 LR_MILESTONES=2000,2600 SEED=2 VAL_EVERY=250 CKPT_EVERY=50 \
bash scripts/train.sh
