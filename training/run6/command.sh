#!/usr/bin/env bash
# Training run 6 (issue 19): the whole network end to end on the Middlebury training scenes and 12 synthetic ones.
# (training/full_run.sh; STEPS=N to stop elsewhere, BIN=PATH a binary built before).
set -euo pipefail
OUT=training/run6 FREEZE=none SYNTH=12 STEPS="${STEPS:-1000}" SEED=6 LR_MILESTONES=700,850 \
    bash "$(dirname "$0")/../full_run.sh"
