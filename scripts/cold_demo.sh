#!/usr/bin/env bash
# Demo cold start: `ddlmvs infer assets/demo` (bundled PatchmatchNet weights,
# the README's defaults) with empty Mesa and ddlmvs caches (fresh temporary
# folders), then once more with the caches that run filled (warm); prints
# both wall times and each run's own summary. Builds the release binary when
# it is missing. Run from anywhere:
#   bash scripts/cold_demo.sh [SCENE]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
BIN=./target/release/ddlmvs
if [ ! -x "$BIN" ]; then
    cargo build --release --locked
fi
SCENE="${1:-assets/demo}"
tmp="$(mktemp -d "${TMPDIR:-/tmp}/ddlmvs-cold-demo.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/mesa" "$tmp/ddlmvs"
export MESA_SHADER_CACHE_DIR="$tmp/mesa" DDLMVS_CACHE_DIR="$tmp/ddlmvs"
unset MESA_SHADER_CACHE_DISABLE MESA_GLSL_CACHE_DISABLE

# run NAME: one `ddlmvs infer` into $tmp/out-NAME; prints its wall seconds.
run() {
    local start end
    start=$(date +%s.%N)
    if ! "$BIN" infer "$SCENE" --out "$tmp/out-$1" 2>"$tmp/$1.log"; then
        cat "$tmp/$1.log" >&2
        echo "ddlmvs infer failed ($1 run)" >&2
        exit 1
    fi
    end=$(date +%s.%N)
    awk -v s="$start" -v e="$end" 'BEGIN { printf "%.2f", e - s }'
}

echo "scene: $SCENE; caches: $tmp (empty)"
cold=$(run cold)
echo "cold: $cold s wall ($(tail -n 1 "$tmp/cold.log"))"
warm=$(run warm)
echo "warm: $warm s wall ($(tail -n 1 "$tmp/warm.log"))"
echo "RESULT demo_cold_seconds $cold"
echo "RESULT demo_warm_seconds $warm"
