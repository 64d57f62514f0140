#!/usr/bin/env python3
"""Reconstruct a COLMAP database written by `man colmap` with pycolmap's incremental mapper
and compare the cameras with the ground truth of `man generate --views`.

Usage: python tests/python/colmap_check.py DATABASE IMAGES CAMERAS_JSON OUT_DIR

Prints one JSON line: images, registered, points, mean reprojection error (px), and the
camera-centre errors after a similarity alignment (Umeyama), as a share of the ground-truth
cameras' extent (the largest distance between two centres).
"""
import json
import sys

import numpy as np
import pycolmap


def umeyama(src, dst):
    """Scale s, rotation R and translation t minimising |s·R·src + t − dst|²."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    r = u @ sign @ vt
    s = np.trace(np.diag(d) @ sign) / (a**2).sum(1).mean()
    return s, r, mu_d - s * r @ mu_s


def main(database, images, cameras_json, out):
    truth = json.load(open(cameras_json))
    options = pycolmap.IncrementalPipelineOptions()
    reconstructions = pycolmap.incremental_mapping(database, images, out, options=options)
    if not reconstructions:
        print(json.dumps({"images": len(truth), "registered": 0}))
        return
    rec = max(reconstructions.values(), key=lambda r: r.num_reg_images())
    names, est, gt = [], [], []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        names.append(image.name)
        est.append(image.projection_center())
        gt.append(truth[image.name]["centre"])
    est, gt = np.array(est), np.array(gt)
    s, r, t = umeyama(est, gt)
    aligned = (s * (r @ est.T)).T + t
    extent = max(np.linalg.norm(a - b) for a in gt for b in gt)
    errors = np.linalg.norm(aligned - gt, axis=1) / extent
    print(json.dumps({
        "images": len(truth),
        "registered": len(names),
        "points": rec.num_points3D(),
        "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        "max_centre_error": float(errors.max()),
        "mean_centre_error": float(errors.mean()),
    }))


if __name__ == "__main__":
    main(*sys.argv[1:5])
