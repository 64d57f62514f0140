#!/usr/bin/env python3
"""Read `man extract` / `man match-pairs` outputs the way hloc's readers do and print what
they give, as JSON, for the Rust test to compare.

Usage: python tests/python/hloc_check.py FEATURES MATCHES PAIRS

hloc's readers (hloc/utils/io.py), restated: `get_keypoints(path, name)` is
`f[name]['keypoints'].__array__()`; `get_matches(path, name0, name1)` looks up the pair
group `names_to_pair(name0, name1)` = name0.replace('/', '-') + '/' + name1.replace('/', '-')
(or the reversed pair, then flips the columns), reads `matches0` and `matching_scores0`, and
keeps the rows whose match is not −1 as (i, j) pairs.
"""
import json
import sys

import h5py
import numpy as np


def names_to_pair(name0, name1, separator="/"):
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def get_keypoints(path, name):
    with h5py.File(str(path), "r", libver="latest") as hfile:
        dset = hfile[name]["keypoints"]
        return dset.__array__(), dset.dtype


def find_pair(hfile, name0, name1):
    pair = names_to_pair(name0, name1)
    if pair in hfile:
        return pair, False
    pair = names_to_pair(name1, name0)
    if pair in hfile:
        return pair, True
    raise ValueError(f"no pair {name0} {name1}")


def get_matches(path, name0, name1):
    with h5py.File(str(path), "r", libver="latest") as hfile:
        pair, reverse = find_pair(hfile, name0, name1)
        matches = hfile[pair]["matches0"].__array__()
        scores = hfile[pair]["matching_scores0"].__array__()
        dtypes = (str(hfile[pair]["matches0"].dtype), str(hfile[pair]["matching_scores0"].dtype))
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return matches, scores[idx], dtypes


def main(features, matches, pairs):
    out = {"images": {}, "pairs": []}
    with h5py.File(features, "r") as f:
        names = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Group) and "keypoints" in o else None)
        for name in names:
            kp, dtype = get_keypoints(features, name)
            g = f[name]
            desc = g["descriptors"][()].astype(np.float64)
            out["images"][name] = {
                "keypoints": kp.astype(np.float64).tolist(),
                "dtypes": [str(dtype), str(g["descriptors"].dtype), str(g["scores"].dtype), str(g["image_size"].dtype)],
                "descriptor_shape": list(desc.shape),
                "descriptor_norms": np.linalg.norm(desc, axis=0).tolist(),
                "image_size": g["image_size"][()].tolist(),
            }
    for line in open(pairs):
        if not line.strip():
            continue
        name0, name1 = line.split()
        m, s, dtypes = get_matches(matches, name0, name1)
        out["pairs"].append({"names": [name0, name1], "matches": m.tolist(), "dtypes": list(dtypes)})
    print(json.dumps(out))


if __name__ == "__main__":
    main(*sys.argv[1:4])
