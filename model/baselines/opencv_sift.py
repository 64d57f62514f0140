#!/usr/bin/env python3
"""SIFT + Lowe's ratio test (OpenCV) as match files that `man eval --matches DIR` and
`man eval-homography --matches DIR` score with the project's own RANSAC and metrics.

    python model/baselines/opencv_sift.py --pairs PAIRS.txt --images DIR -o OUT
    python model/baselines/opencv_sift.py --sequences ../shared/data/oxford/boat ... -o OUT

Writes SuperGlue's per-pair .npz (keypoints0, keypoints1 in original pixels with (0, 0) the
centre of the top-left pixel, matches: index into keypoints1 or -1, match_confidence) as
OUT/{stem0}_{stem1}_matches.npz, and for sequences OUT/{sequence}/img1_imgK_matches.npz.
Needs opencv-python-headless and numpy (the test venv has both).
"""
import argparse
import os
import sys

import cv2
import numpy as np


def load(path, resize):
    image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if image is None:
        sys.exit(f"error: {path}: cannot read the image")
    scale = 1.0
    if resize:
        scale = resize / max(image.shape)
        size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image, scale


def match(path0, path1, sift, ratio, resize):
    out = []
    for path in (path0, path1):
        image, scale = load(path, resize)
        keypoints, descriptors = sift.detectAndCompute(image, None)
        # Back to original pixels with centre-aligned pixel grids, as `man` reports them.
        points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        out.append(((points + 0.5) / scale - 0.5, descriptors))
    (k0, d0), (k1, d1) = out
    matches = -np.ones(len(k0), np.int64)
    confidence = np.zeros(len(k0), np.float32)
    if d0 is not None and d1 is not None and len(k1) >= 2:
        for pair in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2):
            if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
                matches[pair[0].queryIdx] = pair[0].trainIdx
                confidence[pair[0].queryIdx] = 1.0 - pair[0].distance / max(pair[1].distance, 1e-9)
    return k0, k1, matches, confidence


def stem(path):
    return os.path.splitext(os.path.basename(path))[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", help="a SuperGlue pairs file (name0 name1 ...)")
    parser.add_argument("--images", help="the folder the pairs file's names are relative to")
    parser.add_argument("--sequences", nargs="*", default=[], help="Oxford/HPatches folders")
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--ratio", type=float, default=0.8)
    parser.add_argument("--resize", type=int, default=None, help="longest side, as man's --resize")
    parser.add_argument("-o", "--out", required=True)
    args = parser.parse_args()
    sift = cv2.SIFT_create(nfeatures=args.max_keypoints)
    jobs = []
    if args.pairs:
        with open(args.pairs) as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 2:
                    p0, p1 = (os.path.join(args.images or ".", n) for n in parts[:2])
                    jobs.append((p0, p1, os.path.join(args.out, f"{stem(p0)}_{stem(p1)}_matches.npz")))
    for folder in args.sequences:
        name = os.path.basename(os.path.normpath(folder))
        images = sorted(f for f in os.listdir(folder) if f.startswith("img"))
        first = next(f for f in images if stem(f) == "img1")
        for other in images:
            if stem(other) != "img1" and os.path.exists(os.path.join(folder, f"H1to{stem(other)[3:]}p")):
                jobs.append((os.path.join(folder, first), os.path.join(folder, other),
                             os.path.join(args.out, name, f"img1_{stem(other)}_matches.npz")))
    for p0, p1, target in jobs:
        k0, k1, matches, confidence = match(p0, p1, sift, args.ratio, args.resize)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        np.savez(target, keypoints0=k0, keypoints1=k1, matches=matches, match_confidence=confidence)
    print(f"wrote {len(jobs)} match files to {args.out}")


if __name__ == "__main__":
    main()
