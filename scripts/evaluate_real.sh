#!/usr/bin/env bash
# Both heads on the Middlebury scenes held out from training (issue 18):
# `infer` on the views with ground truth (1 and 5) with 4 sources, then
# `eval --compare` per scene, into OUT/<scene>/ (eval.txt, eval.json) and a
# summary table OUT/real_heldout.md. WEIGHTS: the DDL weights to score
# (default: the bundled ones); DDL_ARGS: more infer options for the DDL head.
# Needs ../shared/data/middlebury.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${BIN:-./target/release/ddlmvs}"
M="${MIDDLEBURY:-../shared/data/middlebury}"
SCENES="${SCENES:-Baby3 Cloth4 Dolls Lampshade1 Wood2}"
OUT="${OUT:-out/real_heldout}"
weights=(); if [ -n "${WEIGHTS:-}" ]; then weights=(--weights "$WEIGHTS"); fi
# DDL_ARGS: more infer options for the DDL head, e.g. "--stage3-propagation on"
read -r -a ddl_args <<< "${DDL_ARGS:-}"
mkdir -p "$OUT"
for s in $SCENES; do
    d="$OUT/$s"
    "$BIN" infer "$M/$s" --views 1,5 --src-views 4 --head patchmatchnet --out "$d/pm" >/dev/null
    "$BIN" infer "$M/$s" --views 1,5 --src-views 4 --head ddl "${weights[@]}" "${ddl_args[@]}" --out "$d/ddl" >/dev/null
    "$BIN" eval "$d/pm" "$M/$s" --compare "$d/ddl" --labels PatchmatchNet,DDL --json "$d/eval.json" > "$d/eval.txt"
    "$BIN" eval "$d/ddl" "$M/$s" > "$d/eval_ddl.txt"
    echo "$s done"
done
# summary: per scene, both heads' totals (MAE, bias, boundary MAE) and the DDL head's edge and mixture lines
{
    echo "| scene | PatchmatchNet MAE | DDL MAE | ratio | PM boundary | DDL boundary | ratio | PM bias | DDL bias | DDL edge contrast | DDL mixture |"
    echo "|---|---|---|---|---|---|---|---|---|---|---|"
    for s in $SCENES; do
        awk -v scene="$s" '
            /^A: /{blk="A"} /^B: /{blk="B"}
            $1=="total" && NF==9 && blk!="" {mae[blk]=$2; bias[blk]=$3; bd[blk]=$5}
            /^edge map: texture contrast/ {c=$5}
            /^mixture:/ {sub(/^mixture: /, ""); mix=$0}
            END {printf "| %s | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %+.2f | %+.2f | %s | %s |\n", scene, mae["A"], mae["B"], mae["B"]/mae["A"], bd["A"], bd["B"], bd["B"]/bd["A"], bias["A"], bias["B"], c, mix}
        ' "$OUT/$s/eval.txt" "$OUT/$s/eval_ddl.txt"
    done
} > "$OUT/real_heldout.md"
cat "$OUT/real_heldout.md"
