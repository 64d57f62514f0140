#!/usr/bin/env bash
# Evaluates a MAN model with an ALIKE γ against mutual nearest neighbours on the same ALIKE
# descriptors and keypoints, and against OpenCV SIFT + ratio test scored by the same RANSAC and
# metrics (--matches): Oxford (bikes, boat, leuven; 640 px, 1024 keypoints), the ScanNet
# sample (640 px), and the detector-oblivious table on Oxford. Text tables go to target/eval/.
# Usage: bash model/evaluate-alike.sh MODEL_DIR [MAN_BINARY]
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:?usage: bash model/evaluate-alike.sh MODEL_DIR [MAN_BINARY]}
man=${2:-target/debug/man}
python=${MAN_PYTHON:-.venv/bin/python}
out=target/eval/$(basename "$model")
mkdir -p "$out"
oxford=(../shared/data/oxford/bikes ../shared/data/oxford/boat ../shared/data/oxford/leuven)
scannet=(--pairs ../shared/data/scannet-sample/pairs_with_gt.txt --images ../shared/data/scannet-sample/images)
[ -d target/sift/oxford ] || "$python" model/baselines/opencv_sift.py --sequences "${oxford[@]}" --resize 640 -o target/sift/oxford
[ -d target/sift/scannet ] || "$python" model/baselines/opencv_sift.py "${scannet[@]}" --resize 640 -o target/sift/scannet
"$man" eval-homography "${oxford[@]}" --model "$model" --resize 640 --max-keypoints 1024 \
    --matcher man,nn-mutual --matches target/sift/oxford | tee "$out/oxford.txt"
"$man" eval "${scannet[@]}" --model "$model" --resize 640 --max-keypoints 1024 \
    --matcher man,nn-mutual --matches target/sift/scannet | tee "$out/scannet.txt"
for detector in harris shi-tomasi fast grid alike; do
    echo "-- $detector" | tee -a "$out/detectors.txt"
    "$man" eval-homography "${oxford[@]}" --model "$model" --resize 640 --max-keypoints 1024 \
        --detector "$detector" --matcher man,nn-mutual | tee -a "$out/detectors.txt"
done
