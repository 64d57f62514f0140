#!/usr/bin/env bash
# The whole test suite. Installs what it needs when missing (a Python venv with onnx,
# onnxruntime, numpy, Pillow, OpenCV, h5py and pycolmap from tests/requirements.txt), points the `ort` feature at the
# onnxruntime library of that wheel, then runs every Rust test. It changes nothing outside the
# project's folders (.venv, target/). With MAN_AVX512_EMULATED=1, on an x86 CPU without AVX-512,
# it also runs man-simd's tests on an emulated one (tests/avx512-emulated.sh, which installs
# Bochs and a kernel with apt-get: hence opt-in; CI turns it on).
set -euo pipefail
cd "$(dirname "$0")/.."

venv="${MAN_VENV:-$PWD/.venv}"
if ! "$venv/bin/python" -c "import onnx, onnxruntime, numpy, PIL, cv2, h5py, pycolmap" 2>/dev/null; then
  echo "setting up $venv (onnx, onnxruntime, numpy, Pillow, OpenCV, h5py, pycolmap)"
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/requirements.txt
fi
export MAN_PYTHON="$venv/bin/python"
ORT_DYLIB_PATH="$("$MAN_PYTHON" -c 'import glob, os, onnxruntime; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so*")))[-1])')"
export ORT_DYLIB_PATH

rm -f target/fuzz-report.txt
cargo test --workspace --all-targets --features ort
if [ "$(uname -m)" = x86_64 ] && ! grep -qw avx512f /proc/cpuinfo; then
  if [ "${MAN_AVX512_EMULATED:-0}" = 1 ]; then
    echo "this CPU has no AVX-512, so man-simd's AVX-512 forms are tested on an emulated one:"
    bash tests/avx512-emulated.sh
  else
    echo "this CPU has no AVX-512: man-simd's AVX-512 forms were not run (MAN_AVX512_EMULATED=1 runs them on an emulated CPU)"
  fi
fi
echo "fuzzing (tests/fuzz.rs):"
cat target/fuzz-report.txt
awk '{ for (i = 1; i < NF; i++) { if ($i == "executions") n += $(i + 1); if ($i == "cpu") s += $(i + 1) } }
     END { printf "fuzzing total: %d executions, %.1f s CPU, 0 crashes (any crash fails the suite)\n", n, s }' target/fuzz-report.txt
