#!/usr/bin/env bash
# Training run 7 (issue 19): run 6 with the backbone frozen (only the head learns): its head-only baseline, the same crops step by step.
# (training/full_run.sh; STEPS=N to stop elsewhere, BIN=PATH a binary built before).
set -euo pipefail
OUT=training/run7 FREEZE=backbone SYNTH=12 STEPS="${STEPS:-1000}" SEED=6 LR_MILESTONES=700,850 \
    bash "$(dirname "$0")/../full_run.sh"
