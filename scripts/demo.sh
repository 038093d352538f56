#!/usr/bin/env bash
# One command from a fresh clone to a fused point cloud: installs Mesa's
# lavapipe when no Vulkan driver is present, builds, then runs `ddlmvs run`
# (infer + fuse) on a scene (default: the bundled demo scene) with the bundled
# PatchmatchNet weights: nothing outside the repository is needed.
#   bash scripts/demo.sh [SCENE] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
ensure_lavapipe
cargo build --release --locked
SCENE="${1:-assets/demo}"
OUT="${2:-out/$(basename "$SCENE")}"
# WEIGHTS=FILE uses other weights than the bundled PatchmatchNet ones
weights=(); if [ -n "${WEIGHTS:-}" ]; then weights=(--weights "$WEIGHTS"); fi
./target/release/ddlmvs run "$SCENE" "${weights[@]}" --out "$OUT"
echo "depth maps: $OUT/depth_est, previews: $OUT/preview, point cloud: $OUT/fused.ply"
