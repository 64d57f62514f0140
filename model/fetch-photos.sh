#!/usr/bin/env bash
# Real photographs for training on a frozen pretrained γ: the photographs (not the
# illustrations, each looked at) of two Debian wallpaper packages, both GPL-2+:
# mate-backgrounds (its nature/ folder) and plasma-workspace-wallpapers. Nothing is
# committed; the model card lists them with their licenses. OpenCV's sample data is never
# used for training. Usage: bash model/fetch-photos.sh [OUT_DIR]   (default target/photos)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/photos}
mkdir -p "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
(cd "$tmp" && apt-get download mate-backgrounds plasma-workspace-wallpapers >/dev/null 2>&1)
for deb in "$tmp"/*.deb; do dpkg-deb -x "$deb" "$tmp/x"; done
mate=(Aqua Blinds Dune FreshFlower Garden GreenMeadow LadyBird RainDrops Storm TwoWings Wood YellowFlower)
plasma=(BytheWater ColdRipple ColorfulCups DarkestHour EveningGlow FallenLeaf Grey OneStandsOut Path summer_1am)
for name in "${mate[@]}"; do
  cp "$tmp/x/usr/share/backgrounds/mate/nature/$name.jpg" "$out/mate-$name.jpg"
done
for name in "${plasma[@]}"; do
  # The largest rendition of each wallpaper.
  src=$(ls -S "$tmp/x/usr/share/wallpapers/$name/contents/images/"* | head -1)
  cp "$src" "$out/plasma-$name.${src##*.}"
done
echo "wrote $(ls "$out" | wc -l) photographs to $out"
