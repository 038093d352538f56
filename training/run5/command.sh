#!/usr/bin/env bash
# Training run 5 (issue 19): run 4 with the backbone frozen (only the head learns): its head-only baseline, the same crops step by step.
# (training/full_run.sh; STEPS=N to stop elsewhere, BIN=PATH a binary built before).
set -euo pipefail
OUT=training/run5 FREEZE=backbone SYNTH=0 STEPS="${STEPS:-3000}" SEED=4 LR_MILESTONES=2000,2600 \
    bash "$(dirname "$0")/../full_run.sh"
