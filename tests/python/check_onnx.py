"""Validates ONNX files with the official checker and strict shape inference.

Usage: check_onnx.py FILE...   Prints one line per file; exits 1 if any file fails.
"""
import sys

import onnx
import onnx.checker
import onnx.shape_inference


def check(path):
    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    inferred = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True, data_prop=True)
    outputs = {o.name for o in inferred.graph.output}
    if not outputs:
        raise ValueError("no outputs")
    return f"opset {model.opset_import[0].version}, {len(model.graph.node)} nodes"


def main(paths):
    failed = 0
    for path in paths:
        try:
            print(f"ok {path}: {check(path)}")
        except Exception as e:  # report every file, then fail
            failed += 1
            print(f"FAIL {path}: {type(e).__name__}: {e}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
