#!/usr/bin/env bash
# Re-exports the graphs of the shipped default model into export/. A test fails when these
# files drift from model/man-default.
set -euo pipefail
cd "$(dirname "$0")/.."
for graph in full matcher backbone descriptors colmap; do
  cargo run --quiet -- export model/man-default --graph "$graph" -o "export/man-default-$graph.onnx"
done
