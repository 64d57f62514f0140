"""Runs an exported `colmap` graph the way COLMAP 4's ONNX LightGlue slot does
(`--FeatureMatching.type ALIKED_LIGHTGLUE`, src/colmap/feature/onnx_matchers.cc), on the
keypoints and descriptors of a COLMAP database, and prints the matches it keeps as JSON.

    python tests/python/colmap_matcher_check.py GRAPH.onnx DATABASE.db PAIRS.txt [MIN_SCORE]

What COLMAP checks and does, repeated here:
- six inputs, by name and in order kpts0, kpts1, desc0, desc1, image_size0, image_size1, of
  ranks 3, 3, 3, 3, 2, 2; two outputs, matches0 and mscores0, of rank 1 each;
- descriptors of type ALIKED_N16ROT (1) or ALIKED_N32 (2), float32 rows with `cols` in bytes;
- keypoints shifted by -0.5 (COLMAP's origin is the pixel corner, the graph's the centre of
  the top-left pixel), descriptors [1, N, D], the camera's (width, height) as image size;
- matches0 must be as long as image 1 has keypoints; a match is kept when matches0 >= 0 and
  mscores0 >= MIN_SCORE (COLMAP's lightglue_min_score, 0.1 by default).
"""
import json
import sqlite3
import sys

import numpy as np
import onnxruntime as ort

INPUTS = [("kpts0", 3), ("kpts1", 3), ("desc0", 3), ("desc1", 3), ("image_size0", 2), ("image_size1", 2)]
OUTPUTS = [("matches0", 1), ("mscores0", 1)]
ALIKED_TYPES = (1, 2)


def check_signature(session):
    inputs = [(i.name, len(i.shape)) for i in session.get_inputs()]
    outputs = [(o.name, len(o.shape)) for o in session.get_outputs()]
    assert inputs == INPUTS, f"inputs {inputs}, COLMAP expects {INPUTS}"
    assert outputs == OUTPUTS, f"outputs {outputs}, COLMAP expects {OUTPUTS}"


def features(db, image_id):
    rows, cols, data = db.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)).fetchone()
    keypoints = np.frombuffer(data, dtype=np.float32).reshape(rows, cols)[:, :2]
    kind, n, width, blob = db.execute(
        "SELECT type, rows, cols, data FROM descriptors WHERE image_id = ?", (image_id,)
    ).fetchone()
    assert kind in ALIKED_TYPES, f"descriptor type {kind} is not ALIKED's"
    assert width % 4 == 0 and n == rows, (width, n, rows)
    descriptors = np.frombuffer(blob, dtype=np.float32).reshape(n, width // 4)
    w, h = db.execute(
        "SELECT width, height FROM cameras JOIN images USING (camera_id) WHERE image_id = ?", (image_id,)
    ).fetchone()
    return {
        "kpts": (keypoints - 0.5).astype(np.float32)[None],
        "desc": descriptors[None],
        "size": np.array([[w, h]], dtype=np.float32),
        "count": rows,
    }


def main(graph, database, pairs_file, min_score=0.1):
    session = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
    check_signature(session)
    db = sqlite3.connect(database)
    ids = dict(db.execute("SELECT name, image_id FROM images"))
    result = {}
    with open(pairs_file) as f:
        pairs = [line.split() for line in f if line.strip()]
    for name0, name1 in pairs:
        a, b = features(db, ids[name0]), features(db, ids[name1])
        feeds = {
            "kpts0": a["kpts"], "kpts1": b["kpts"], "desc0": a["desc"], "desc1": b["desc"],
            "image_size0": a["size"], "image_size1": b["size"],
        }
        matches0, mscores0 = session.run(["matches0", "mscores0"], feeds)
        assert matches0.ndim == 1 and matches0.shape[0] == a["count"], matches0.shape
        assert mscores0.shape == matches0.shape, mscores0.shape
        kept = [
            [i, int(j), float(mscores0[i])]
            for i, j in enumerate(matches0)
            if j >= 0 and mscores0[i] >= min_score
        ]
        assert all(j < b["count"] for _, j, _ in kept)
        result[f"{name0} {name1}"] = kept
    print(json.dumps(result))


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    main(*sys.argv[1:4], *(float(v) for v in sys.argv[4:]))
