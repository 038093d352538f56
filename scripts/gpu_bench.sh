#!/usr/bin/env bash
# Speed on the machine at hand (meant for a real GPU; runs on lavapipe too, slowly):
# synthetic scenes at 640x480 and 1600x1200 (VIEWS views each), `ddlmvs infer` with
# both heads, cold (empty shader and pipeline caches) then warm (the same caches
# again), wall time and the engine's own compile / per-view figures, as a Markdown
# table ready for the README, with the adapter's name. Needs nothing outside the
# repository. Environment: SIZES (default "640x480 1600x1200"), VIEWS (default 4),
# OUT (default out/gpu_bench). Ends with the FMA peak (benches/peak.rs) in OUT/peak.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f scripts/env.sh ] && source scripts/env.sh
cargo build --release --locked --bin ddlmvs
BIN=./target/release/ddlmvs
OUT="${OUT:-out/gpu_bench}"
SIZES="${SIZES:-640x480 1600x1200}"
VIEWS="${VIEWS:-4}"
mkdir -p "$OUT"
adapter=$("$BIN" devices 2>/dev/null | sed -n 's/^engine uses: //p')
echo "adapter: ${adapter:-unknown}"
rows=()
for size in $SIZES; do
    scene="$OUT/scene_$size"
    [ -f "$scene/pair.txt" ] || "$BIN" synth "$scene" --seed 1002 --views "$VIEWS" --size "$size" --lighting >/dev/null
    for head in patchmatchnet ddl; do
        caches=$(mktemp -d)
        for run in cold warm; do
            # cold: every cache the stack keeps (Mesa, NVIDIA, ours) starts empty; warm reuses them
            log="$OUT/${size}_${head}_${run}.log"
            t0=$(date +%s%N)
            MESA_SHADER_CACHE_DIR="$caches/mesa" __GL_SHADER_DISK_CACHE_PATH="$caches/nv" \
                __GL_SHADER_DISK_CACHE_SKIP_CLEANUP=1 DDLMVS_CACHE_DIR="$caches/ddlmvs" \
                "$BIN" infer "$scene" --head "$head" --out "$OUT/pred_${size}_${head}" >"$log" 2>&1 \
                || { echo "infer failed ($size, $head, $run):"; tail -20 "$log"; exit 1; }
            t1=$(date +%s%N)
            ms=$(( (t1 - t0) / 1000000 ))
            compile=$(grep -o 'compiled [0-9]* kernels in [0-9.]* s' "$log" | tail -1 | sed 's/compiled \([0-9]*\) kernels in \([0-9.]*\) s/\1 kernels, \2 s/')
            per_view=$(grep -o '([0-9.]* s per view)' "$log" | tail -1 | tr -d '()' | sed 's/ per view//')
            rows+=("| $size | $head | $run | $((ms / 1000)).$(printf '%01d' $(( (ms % 1000) / 100 ))) s | ${compile:-none} | ${per_view:--} |")
            echo "${rows[-1]}"
        done
        rm -rf "$caches"
    done
done
{
    echo "Measured by scripts/gpu_bench.sh on ${adapter:-unknown}, $VIEWS views per scene, 4 sources at most, files written."
    echo
    echo "| size | head | caches | wall (whole command) | compiled | per view |"
    echo "|---|---|---|---|---|---|"
    printf '%s\n' "${rows[@]}"
} | tee "$OUT/table.md"
# the device's fp32 FMA peak and the DDL head's layers against it (kept apart
# from the table: a failure here does not lose the figures above)
cargo bench --bench peak 2>&1 | grep -E '^RESULT|best' | tee "$OUT/peak.txt" || true
