#!/usr/bin/env bash
# Evaluates the shipped default model and the ablation models: held-out generated pairs
# (relative pose) and the Oxford sequences in ../shared/data (homography), each against
# mutual nearest neighbours on the model's own descriptors, plus the detector-oblivious table
# (trained with harris, tested with each detector). Writes text tables into target/eval/.
# Usage: bash model/evaluate.sh [MAN_BINARY [models|detectors]] (both parts by default)
set -euo pipefail
cd "$(dirname "$0")/.."
man=${1:-target/debug/man}
part=${2:-all}
out=target/eval
mkdir -p "$out"
holdout=target/holdout
[ -d target/textures ] || bash model/fetch-textures.sh
[ -f "$holdout/pairs.txt" ] || "$man" generate --config model/train/man-tiny-generated.json --pairs 100 --seed 1000003 -o "$holdout"
oxford=(../shared/data/oxford/bikes ../shared/data/oxford/boat ../shared/data/oxford/leuven)
# Generated pairs: at the training size; Oxford scaled so its longest side is 320 pixels.
gen=(--pairs "$holdout/pairs.txt" --images "$holdout/images" --max-keypoints 256)
oxf=(--max-keypoints 512 --resize 320)
if [ "$part" != detectors ]; then
for model in model/man-tiny-generated model/ablation/1-single model/ablation/2-single-ove model/ablation/5-multi; do
    name=$(basename "$model")
    echo "== $name" | tee "$out/$name.txt"
    "$man" eval "${gen[@]}" --model "$model" --matcher man,nn-mutual | tee -a "$out/$name.txt"
    "$man" eval-homography "${oxford[@]}" "${oxf[@]}" --model "$model" --matcher man,nn-mutual | tee -a "$out/$name.txt"
done
fi
[ "$part" = models ] && exit 0
echo "== detectors" | tee "$out/detectors.txt"
for detector in harris shi-tomasi fast grid; do
    echo "-- $detector" | tee -a "$out/detectors.txt"
    "$man" eval "${gen[@]}" --model model/man-tiny-generated --detector "$detector" --matcher man,nn-mutual \
        | tee -a "$out/detectors.txt"
    "$man" eval-homography "${oxford[@]}" "${oxf[@]}" --model model/man-tiny-generated --detector "$detector" \
        --matcher man,nn-mutual | tee -a "$out/detectors.txt"
done
