#!/usr/bin/env bash
# Training run 3 (issue 18): run 2 (the bundled head) fine-tuned further with two loss terms
# beyond the paper (edge factor 5 on depth-edge pixels, other-surface NLL 2), same
# 11 Middlebury scenes; 5 more held out for validation. Resumes when run again.
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/middlebury_split.sh
WEIGHTS=assets/weights/ddlmvs.safetensors OUT=training/run3 \
STEPS="${STEPS:-1000}" LR=1e-3 LR_MILESTONES=600,800 SEED=3 VAL_EVERY=200 CKPT_EVERY=50 \
TRAIN_ARGS="--edge-pos-weight 5 --surface-weight 2" \
bash scripts/train.sh
