#!/usr/bin/env python3
"""Reference results from OpenCV for cross-checking the Rust geometry code.

Usage: opencv_check.py INPUT.json [THRESHOLD]

INPUT.json: {"p0": [[x, y], ...], "p1": [[x, y], ...], "K0": 3x3, "K1": 3x3}
with pixel correspondences. THRESHOLD is the essential-matrix RANSAC
threshold in normalised camera coordinates (default: 1 px over the mean
focal length, as in SuperGlue). Prints JSON {"R", "t", "H", ...}; R and t are
null when no essential matrix was found, H is null when no homography was.

Conventions match the Rust crate: x1^T E x0 = 0, X1 = R X0 + t, x1 ~ H x0.
"""
import json
import sys

import cv2
import numpy as np


def normalise(points, K):
    """Pixel -> normalised camera coordinates (K^-1 x)."""
    homogeneous = np.hstack([points, np.ones((len(points), 1))])
    x = homogeneous @ np.linalg.inv(K).T
    return x[:, :2] / x[:, 2:]


def essential_pose(x0, x1, threshold):
    """findEssentialMat + recoverPose on normalised points (focal 1, pp 0).

    findEssentialMat may stack several 3x3 solutions; like SuperGlue's
    estimate_pose, keep the one with most points passing the cheirality test.
    """
    E, mask = cv2.findEssentialMat(x0, x1, focal=1.0, pp=(0.0, 0.0),
                                   method=cv2.RANSAC, prob=0.99999,
                                   threshold=threshold)
    if E is None:
        return None
    best = None
    for e in np.split(E, len(E) // 3):
        n, R, t, _ = cv2.recoverPose(e, x0, x1, focal=1.0, pp=(0.0, 0.0),
                                     mask=mask.copy())
        if best is None or n > best["n_good"]:
            best = {"E": e.tolist(), "R": R.tolist(), "t": t.ravel().tolist(),
                    "n_good": int(n), "inliers": int(mask.sum())}
    return best


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    with open(sys.argv[1]) as f:
        data = json.load(f)
    p0 = np.asarray(data["p0"], dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(data["p1"], dtype=np.float64).reshape(-1, 2)
    K0 = np.asarray(data["K0"], dtype=np.float64)
    K1 = np.asarray(data["K1"], dtype=np.float64)
    if len(sys.argv) == 3:
        threshold = float(sys.argv[2])
    else:
        threshold = 1.0 / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])

    out = {"R": None, "t": None, "E": None, "H": None}
    if len(p0) >= 5:
        pose = essential_pose(normalise(p0, K0), normalise(p1, K1), threshold)
        if pose is not None:
            out.update(pose)
    if len(p0) >= 4:
        H, mask = cv2.findHomography(p0, p1, cv2.RANSAC, 3.0)
        if H is not None:
            out["H"] = H.tolist()
            out["homography_inliers"] = int(mask.sum())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
