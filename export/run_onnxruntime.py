"""Runs an exported MAN full graph with onnxruntime on two images and two keypoint files,
and prints the same JSON as `man match` (without resizing).

    python export/run_onnxruntime.py man-default-full.onnx IMAGE0 IMAGE1 KEYPOINTS0 KEYPOINTS1

Needs numpy, onnxruntime and Pillow. Images enter in [0, 1] as in `man`, in the channels the
graph's `image0` input declares: RGB for a model with an ALIKE γ (a gray image replicated to
three channels), grayscale for a VGG γ (8-bit and 16-bit gray images as they are, colour
images with the Rec. 709 luma weights). Keypoint files:
JSON ([[x, y], ...] or {"keypoints": [...]}), CSV (x, y per row) or .npy (float [K, 2]), in
pixels with (0, 0) the centre of the top-left pixel.
"""
import json
import sys
import time

import numpy as np
import onnxruntime as ort
from PIL import Image


def load_image(path, channels):
    """[channels, H, W] float32 in [0, 1]."""
    image = Image.open(path)
    if image.mode in ("L", "I;16", "I;16B", "I"):
        data = np.asarray(image).astype(np.float32)
        gray = data / (65535.0 if data.max() > 255 else 255.0)
        return np.repeat(gray[None], channels, axis=0)
    rgb = np.asarray(image.convert("RGB")).astype(np.float32) / 255.0
    if channels == 3:
        return np.ascontiguousarray(rgb.transpose(2, 0, 1))
    return (rgb @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32))[None]


def load_keypoints(path):
    if path.endswith(".npy"):
        points = np.load(path)
    elif path.endswith(".json"):
        with open(path) as f:
            data = json.load(f)
        points = np.array(data["keypoints"] if isinstance(data, dict) else data, dtype=np.float32)
    else:
        points = np.loadtxt(path, delimiter=",", ndmin=2)
    return np.asarray(points, dtype=np.float32).reshape(-1, 2)


def main(model_path, image0, image1, keypoints0, keypoints1):
    start = time.perf_counter()
    session = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
    channels = next(i.shape[1] for i in session.get_inputs() if i.name == "image0")
    images = [load_image(image0, channels), load_image(image1, channels)]
    kps = [load_keypoints(keypoints0), load_keypoints(keypoints1)]
    loaded = time.perf_counter()
    m, n = len(kps[0]), len(kps[1])
    if m == 0 or n == 0:  # the graph needs M, N >= 1 (ArgMax over an empty axis)
        matches0, scores0 = np.full(m, -1, dtype=np.int64), np.zeros(m, dtype=np.float32)
    else:
        feeds = {
            "image0": images[0][None],
            "image1": images[1][None],
            "keypoints0": kps[0][None],
            "keypoints1": kps[1][None],
        }
        matches0, _, scores0, _ = session.run(["matches0", "matches1", "matching_scores0", "matching_scores1"], feeds)
        matches0, scores0 = matches0[0], scores0[0]
    done = time.perf_counter()
    matched = [(i, int(j)) for i, j in enumerate(matches0) if j >= 0]
    report = {
        "image0": image0,
        "image1": image1,
        "size0": [images[0].shape[2], images[0].shape[1]],
        "size1": [images[1].shape[2], images[1].shape[1]],
        "keypoints0": kps[0].tolist(),
        "keypoints1": kps[1].tolist(),
        "matches": [[i, j] for i, j in matched],
        "scores": [float(scores0[i]) for i, _ in matched],
        "matches0": [int(j) for j in matches0],
        "matching_scores0": [float(s) for s in scores0],
        "timings": {"load_ms": (loaded - start) * 1e3, "keypoints_ms": 0.0, "match_ms": (done - loaded) * 1e3},
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    if len(sys.argv) != 6:
        sys.exit(__doc__)
    main(*sys.argv[1:])
