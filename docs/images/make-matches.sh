#!/usr/bin/env bash
# Draws docs/images/matches.png: the default model on a photograph from the scikit-image wheel
# (astronaut.png, NASA, public domain) and its view turned by 25°, zoomed to 0.8× and relit, the
# matches coloured by correctness at 3 px under the known homography.
set -euo pipefail
cd "$(dirname "$0")/../.."
bash model/fetch-textures.sh target/textures
cargo run --example make_pair -- target/textures/astronaut.png target/photo-pair
cargo run -- match target/photo-pair/a.png target/photo-pair/b.png \
    --homography target/photo-pair/H.txt --max-keypoints 400 --viz docs/images/matches.png
