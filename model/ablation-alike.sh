#!/usr/bin/env bash
# The paper's ablation (design §6: #1 single arm, #2 + OVE, #4 multi-arm + OVE + DEE, #5 multi-arm
# alone) and a GNN twice as deep as #4, all on ALIKE-n's frozen γ at one budget: the configs of
# model/train/ablation-alike/ (same pool of 500 homographic + 500 scene pairs, seed, nearest-
# neighbour start and 500-step schedule). Two runs at a time, one thread each; the first builds
# the descriptor pool and the others share it (hard links: the pool's key is the same). Each
# run resumes where it stopped, so the script can be rerun after an interruption.
# Usage: bash model/ablation-alike.sh [MAN_BINARY]; then MAN_RUNTIME=ort bash
# model/evaluate-ablation-alike.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
man=${1:-target/debug/man}
runs=target/runs/ablation-alike
steps=500
mkdir -p "$runs"

train() {
    local name=$1 resume=()
    [ -f "$runs/$name/checkpoint.safetensors" ] && resume=(--resume)
    RAYON_NUM_THREADS=1 "$man" train --config "model/train/ablation-alike/$name.json" --steps "$steps" \
        --out "$runs/$name" "${resume[@]}" >> "$runs/$name.log" 2>&1
}

pool=$runs/4-multi-ove-dee/descriptor-pool.safetensors
share_pool() {
    until [ -f "$pool" ]; do sleep 20; done
    for name in "$@"; do
        mkdir -p "$runs/$name"
        [ -f "$runs/$name/descriptor-pool.safetensors" ] || ln "$pool" "$runs/$name/descriptor-pool.safetensors"
    done
}

(train 4-multi-ove-dee && train 2-single-ove && train 5-multi) &
lane=$!
share_pool 4-multi-ove-dee-deep 1-single 2-single-ove 5-multi
train 4-multi-ove-dee-deep
train 1-single
wait "$lane"
