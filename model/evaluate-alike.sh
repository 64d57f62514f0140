#!/usr/bin/env bash
# Evaluates a MAN model with an ALIKE γ against mutual nearest neighbours on the same ALIKE
# descriptors and keypoints, and against OpenCV SIFT + ratio test scored by the same RANSAC and
# metrics (--matches): Oxford (bikes, boat, leuven; 640 px, 1024 keypoints), the ScanNet
# sample (640 px), the detector-oblivious table on Oxford (SIFT's keypoints given as files
# too), generated hold-outs with small and with wide viewpoint changes (the shortcut test),
# and a match-threshold sweep on homographic pairs of the validation photographs (a stream of
# its own). Text tables go to target/eval/.
# Usage: bash model/evaluate-alike.sh MODEL_DIR [MAN_BINARY]; MAN_RUNTIME=ort runs the graphs in
# onnxruntime (same numbers, parity-tested; faster on ALIKE's full-resolution convolutions).
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:?usage: bash model/evaluate-alike.sh MODEL_DIR [MAN_BINARY]}
man=${2:-target/debug/man}
rt=(--runtime "${MAN_RUNTIME:-tract}")
python=${MAN_PYTHON:-.venv/bin/python}
out=target/eval/$(basename "$model")
mkdir -p "$out"
oxford=(../shared/data/oxford/bikes ../shared/data/oxford/boat ../shared/data/oxford/leuven)
scannet=(--pairs ../shared/data/scannet-sample/pairs_with_gt.txt --images ../shared/data/scannet-sample/images)
config=model/train/man-default.json
validation=target/eval/validation-homographic
[ -d "$validation" ] || "$man" generate --config "$config" --homographic --pairs 50 --seed 3000017 -o "$validation"
: > "$out/thresholds.txt"
for threshold in 0.1 0.2 0.3 0.4 0.5; do
    echo "-- match threshold $threshold" | tee -a "$out/thresholds.txt"
    "$man" eval-homography "$validation"/* --model "$model" "${rt[@]}" --match-threshold "$threshold" --matcher man \
        | tee -a "$out/thresholds.txt"
done
"$man" eval-homography "$validation"/* --model "$model" "${rt[@]}" --matcher nn-mutual | tee -a "$out/thresholds.txt"
for motion in small wide; do
    holdout=target/eval/holdout-$motion
    flag=(); [ "$motion" = wide ] && flag=(--wide)
    [ -f "$holdout/pairs.txt" ] || "$man" generate --config "$config" "${flag[@]}" --pairs 100 --seed 1000003 -o "$holdout"
    sift=target/sift/holdout-$motion
    [ -d "$sift" ] || "$python" model/baselines/opencv_sift.py --pairs "$holdout/pairs.txt" --images "$holdout/images" -o "$sift"
    "$man" eval --pairs "$holdout/pairs.txt" --images "$holdout/images" --model "$model" "${rt[@]}" --max-keypoints 1024 \
        --matcher man,nn-mutual --matches "$sift" | tee "$out/holdout-$motion.txt"
done
[ -d target/sift/oxford ] || "$python" model/baselines/opencv_sift.py --sequences "${oxford[@]}" --resize 640 -o target/sift/oxford
[ -d target/sift/scannet ] || "$python" model/baselines/opencv_sift.py "${scannet[@]}" --resize 640 -o target/sift/scannet
"$man" eval-homography "${oxford[@]}" --model "$model" "${rt[@]}" --resize 640 --max-keypoints 1024 \
    --matcher man,nn-mutual --matches target/sift/oxford | tee "$out/oxford.txt"
"$man" eval "${scannet[@]}" --model "$model" "${rt[@]}" --resize 640 --max-keypoints 1024 \
    --matcher man,nn-mutual --matches target/sift/scannet | tee "$out/scannet.txt"
: > "$out/detectors.txt"
for detector in harris shi-tomasi fast grid alike; do
    echo "-- $detector" | tee -a "$out/detectors.txt"
    "$man" eval-homography "${oxford[@]}" --model "$model" "${rt[@]}" --resize 640 --max-keypoints 1024 \
        --detector "$detector" --matcher man,nn-mutual | tee -a "$out/detectors.txt"
done
echo "-- sift (OpenCV's keypoints, given as files)" | tee -a "$out/detectors.txt"
"$man" eval-homography "${oxford[@]}" --model "$model" "${rt[@]}" --resize 640 --keypoints-from target/sift/oxford \
    --matcher man,nn-mutual | tee -a "$out/detectors.txt"
