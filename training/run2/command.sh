#!/usr/bin/env bash
# Training run 2 (issue 18): the bundled DDL head fine-tuned on real photographs,
# 11 Middlebury scenes; 5 more held out for validation. Resumes when run again.
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/middlebury_split.sh
WEIGHTS=assets/weights/ddlmvs.safetensors OUT=training/run2 \
STEPS="${STEPS:-3000}" LR=2e-4 LR_MILESTONES=2000,2600 SEED=2 VAL_EVERY=250 CKPT_EVERY=50 \
bash scripts/train.sh
