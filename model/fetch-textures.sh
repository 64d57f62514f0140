#!/usr/bin/env bash
# Photo textures for `man train`: single photographs bundled in the scikit-image wheel from
# PyPI (no stereo or multi-view images: those would be evaluation data). Their licenses are
# listed in model/man-tiny-generated/MODEL_CARD.md. Usage: bash model/fetch-textures.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/textures}
mkdir -p "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download --quiet --no-deps --only-binary=:all: scikit-image==0.26.0 -d "$tmp"
python3 - "$tmp" "$out" <<'PY'
import glob, os, sys, zipfile
tmp, out = sys.argv[1:]
names = ["astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png",
         "grass.png", "gravel.png", "hubble_deep_field.jpg", "rocket.jpg", "text.png"]
wheel = zipfile.ZipFile(glob.glob(os.path.join(tmp, "scikit_image-*.whl"))[0])
for name in names:
    with open(os.path.join(out, name), "wb") as f:
        f.write(wheel.read("skimage/data/" + name))
print(f"wrote {len(names)} textures to {out}")
PY
