#!/usr/bin/env bash
# Evaluates the models of model/ablation-alike.sh, each at its own validated threshold: the
# match threshold (0.1, 0.2 or 0.3) with the best AUC@3 on the validation homographic pairs
# (model/evaluate-alike.sh makes them), then Oxford (640 px, 1024 Harris keypoints) and the
# generated hold-out with wide viewpoint changes at that threshold, MAN against nn-mutual on
# the same descriptors. Tables go to target/eval/ablation-alike/.
# Usage: bash model/evaluate-ablation-alike.sh [MAN_BINARY [NAME...]] (default: every model of
# target/runs/ablation-alike); MAN_RUNTIME=ort runs the graphs in
# onnxruntime (the same numbers, parity-tested).
set -euo pipefail
cd "$(dirname "$0")/.."
man=${1:-target/debug/man}
shift $(($# > 0 ? 1 : 0))
rt=(--runtime "${MAN_RUNTIME:-tract}")
runs=target/runs/ablation-alike
out=target/eval/ablation-alike
validation=target/eval/validation-homographic
holdout=target/eval/holdout-wide
oxford=(../shared/data/oxford/bikes ../shared/data/oxford/boat ../shared/data/oxford/leuven)
for needed in "$validation" "$holdout/pairs.txt"; do
    [ -e "$needed" ] || { echo "missing $needed: run model/evaluate-alike.sh once first" >&2; exit 1; }
done
mkdir -p "$out"
names=("$@")
[ ${#names[@]} -gt 0 ] || names=($(ls "$runs"))
for name in "${names[@]}"; do
    model=$runs/$name
    [ -d "$model" ] || continue
    [ -f "$model/weights.safetensors" ] || { echo "skipping $name: not trained" >&2; continue; }
    report=$out/$name.txt
    : > "$report"
    best=0.1 best_auc=-1
    for threshold in 0.1 0.2 0.3; do
        row=$("$man" eval-homography "$validation"/* --model "$model" "${rt[@]}" --match-threshold "$threshold" \
            --matcher man | awk '$1 == "man"')
        echo "validation, threshold $threshold: $row" | tee -a "$report"
        auc=$(echo "$row" | awk '{print $7}')
        if awk -v a="$auc" -v b="$best_auc" 'BEGIN { exit !(a > b) }'; then best=$threshold best_auc=$auc; fi
    done
    echo "-- threshold $best (validation AUC@3 $best_auc)" | tee -a "$report"
    "$man" eval-homography "${oxford[@]}" --model "$model" "${rt[@]}" --resize 640 --max-keypoints 1024 \
        --match-threshold "$best" --matcher man,nn-mutual | tee -a "$report"
    "$man" eval --pairs "$holdout/pairs.txt" --images "$holdout/images" --model "$model" "${rt[@]}" \
        --max-keypoints 1024 --match-threshold "$best" --matcher man,nn-mutual | tee -a "$report"
done
