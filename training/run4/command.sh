#!/usr/bin/env bash
# Training run 4 (issue 19): the whole network end to end on the 11 Middlebury training scenes.
# (training/full_run.sh; STEPS=N to stop elsewhere, BIN=PATH a binary built before).
set -euo pipefail
OUT=training/run4 FREEZE=none SYNTH=0 STEPS="${STEPS:-3000}" SEED=4 LR_MILESTONES=2000,2600 \
    bash "$(dirname "$0")/../full_run.sh"
