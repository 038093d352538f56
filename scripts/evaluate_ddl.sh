#!/usr/bin/env bash
# The README's evidence for the trained DDL head, from the bundled weights:
#  1. held-out synthetic scenes (seeds 1002-1011; 1000-1001 were watched during
#     training), 6 views each at 320x240 and 640x480: both heads, same backbone
#     and views -> docs/heldout/ (results.md, results.json, PR curves, edge figure);
#  2. the real temple scene (no ground truth): `ddlmvs run` with each head, the two
#     fused clouds side by side -> docs/temple_heads.png.
# Environment: SEEDS, SIZES, VIEWS, OUT (default docs), TEMPLE (default ../shared/data/temple),
# WEIGHTS (a DDL-MVS model to score instead of the bundled one).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
ensure_lavapipe
cargo build --release --locked --bin ddlmvs --example heldout --example compare_clouds
OUT="${OUT:-docs}"
ddl_w=(); run_w=()
if [ -n "${WEIGHTS:-}" ]; then ddl_w=(--ddl-weights "$WEIGHTS"); run_w=(--weights "$WEIGHTS"); fi
./target/release/examples/heldout --seeds "${SEEDS:-1002-1011}" --sizes "${SIZES:-320x240,640x480}" \
    --views "${VIEWS:-6}" --data data/heldout --out "$OUT/heldout" "${ddl_w[@]}"
TEMPLE="${TEMPLE:-../shared/data/temple}"
if [ -d "$TEMPLE" ]; then
    for head in patchmatchnet ddl; do
        w=(); if [ "$head" = ddl ]; then w=("${run_w[@]}"); fi
        ./target/release/ddlmvs run "$TEMPLE" --head "$head" "${w[@]}" --out "out/temple_$head" --photo 0.5 --geo-views 2
    done
    ./target/release/examples/compare_clouds out/temple_patchmatchnet out/temple_ddl \
        --labels "PatchmatchNet,DDL (ours)" --title "temple (16 views, 640x480): fused clouds" --out "$OUT/temple_heads.png"
else
    echo "no temple scene at $TEMPLE: skipped the real-scene clouds"
fi
