#!/usr/bin/env python3
"""Independent numpy reference of the ALIKE backbone (t/s/n/l), for parity tests.

Usage:
    python tests/alike_reference.py WEIGHTS.safetensors IMAGE.npy OUT.npz
    python tests/alike_reference.py --self-test [WEIGHTS.safetensors]

IMAGE.npy is float32 [1,3,H,W] in [0,1]; OUT.npz gets `dense` float32
[1,dim,H,W] (unit L2 norm per pixel) and `score` float32 [1,1,H,W].
Everything is computed in float64 so that the reference itself adds no
float32 rounding noise to a parity comparison. Only numpy is needed.
"""
import json
import struct
import sys
import time

import numpy as np

BN_EPS = 1e-5
_ST_DTYPES = {"F32": np.float32}  # anything else (num_batches_tracked: I64) is skipped


def load_safetensors(path):
    """Parse a safetensors file by hand: u64 LE header length, JSON header, raw data."""
    with open(path, "rb") as f:
        blob = f.read()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    base = 8 + n
    out = {}
    for name, info in header.items():
        if name == "__metadata__" or info["dtype"] not in _ST_DTYPES:
            continue
        begin, end = info["data_offsets"]
        arr = np.frombuffer(blob[base + begin : base + end], dtype=np.dtype(_ST_DTYPES[info["dtype"]]).newbyteorder("<"))
        out[name] = arr.reshape(info["shape"]).astype(np.float32)
    return out


# ---- layers; activations are [C, H, W] float64 (batch of one) ----

def conv3x3(x, w):
    """3x3 conv, zero padding 1, stride 1, no bias; im2col via a strided view + tensordot."""
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    cols = np.lib.stride_tricks.sliding_window_view(xp, (3, 3), axis=(1, 2))  # [C,H,W,3,3]
    return np.tensordot(w.astype(np.float64), cols, axes=([1, 2, 3], [0, 3, 4]))  # [O,H,W]


def conv1x1(x, w, b=None):
    y = np.tensordot(w[:, :, 0, 0].astype(np.float64), x, axes=(1, 0))
    return y if b is None else y + b.astype(np.float64)[:, None, None]


def batchnorm(x, p, name):
    g, b, m, v = (p[f"{name}.{k}"].astype(np.float64) for k in ("weight", "bias", "running_mean", "running_var"))
    scale = g / np.sqrt(v + BN_EPS)
    return (x - m[:, None, None]) * scale[:, None, None] + b[:, None, None]


def relu(x):
    return np.maximum(x, 0.0)


def maxpool(x, k):
    # Sizes are multiples of 32 after padding, so k always divides them.
    c, h, w = x.shape
    return x.reshape(c, h // k, k, w // k, k).max(axis=(2, 4))


def interp_matrix(n_in, n_out):
    """[n_out, n_in] linear interpolation weights for align_corners=True."""
    m = np.zeros((n_out, n_in))
    src = np.arange(n_out) * ((n_in - 1) / (n_out - 1)) if n_out > 1 else np.zeros(1)
    i0 = np.clip(np.floor(src).astype(int), 0, n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    frac = src - i0
    rows = np.arange(n_out)
    m[rows, i0] += 1.0 - frac
    m[rows, i1] += frac  # when i1 == i0 (last pixel / n_in == 1) the weights still sum to 1
    return m


def upsample_bilinear(x, h, w):
    my, mx = interp_matrix(x.shape[1], h), interp_matrix(x.shape[2], w)
    return np.einsum("oh,chw,pw->cop", my, x, mx, optimize=True)


# ---- network ----

def conv_bn(x, p, name, k):
    """3x3 conv `convK` then BN `bnK`. Also accepts BN-folded weights (a conv bias and
    no bn tensors), the form the Rust importer produces."""
    y = conv3x3(x, p[f"{name}.conv{k}.weight"])
    if f"{name}.conv{k}.bias" in p:
        y = y + p[f"{name}.conv{k}.bias"].astype(np.float64)[:, None, None]
    if f"{name}.bn{k}.weight" in p:
        y = batchnorm(y, p, f"{name}.bn{k}")
    return y


def basic_block(x, p, name):
    return relu(conv_bn(relu(conv_bn(x, p, name, 1)), p, name, 2))


def res_block(x, p, name):
    y = conv_bn(relu(conv_bn(x, p, name, 1)), p, name, 2)
    return relu(y + conv1x1(x, p[f"{name}.downsample.weight"], p[f"{name}.downsample.bias"]))


def alike_forward(weights, image):
    """weights: name -> array (see load_safetensors); image: [1,3,H,W] in [0,1].
    Returns (dense [1,dim,H,W], score [1,1,H,W]) as float32."""
    assert image.ndim == 4 and image.shape[:2] == (1, 3), image.shape
    _, _, h, w = image.shape
    hp, wp = -(-h // 32) * 32, -(-w // 32) * 32  # round up to a multiple of 32
    x = np.zeros((3, hp, wp))
    x[:, :h, :w] = image[0]

    x1 = basic_block(x, weights, "block1")
    x2 = res_block(maxpool(x1, 2), weights, "block2")
    x3 = res_block(maxpool(x2, 4), weights, "block3")
    x4 = res_block(maxpool(x3, 4), weights, "block4")

    feats = [relu(conv1x1(xk, weights[f"conv{k}.weight"])) for k, xk in enumerate((x1, x2, x3, x4), 1)]
    feats = [feats[0]] + [upsample_bilinear(f, hp, wp) for f in feats[1:]]
    y = np.concatenate(feats, axis=0)

    if "convhead1.weight" in weights:  # alike-l only
        y = relu(conv1x1(y, weights["convhead1.weight"]))
    y = conv1x1(y, weights["convhead2.weight"])[:, :h, :w]

    dim = y.shape[0] - 1
    d = y[:dim]
    d = d / np.maximum(np.linalg.norm(d, axis=0, keepdims=True), 1e-12)
    score = 0.5 * (1.0 + np.tanh(0.5 * y[dim:]))  # sigmoid without overflow warnings
    return d[None].astype(np.float32), score[None].astype(np.float32)


# ---- self-test ----

def _self_test(weights_path=None):
    # Bilinear align_corners, hand cases: corners are copied, midpoints averaged.
    assert np.allclose(interp_matrix(2, 3) @ [0.0, 1.0], [0.0, 0.5, 1.0])
    assert np.allclose(interp_matrix(3, 5) @ [0.0, 2.0, 4.0], [0, 1, 2, 3, 4])
    assert np.allclose(interp_matrix(1, 4) @ [7.0], [7, 7, 7, 7])
    up = upsample_bilinear(np.array([[[0.0, 1.0], [2.0, 3.0]]]), 3, 3)
    assert np.allclose(up[0], [[0, 0.5, 1], [1, 1.5, 2], [2, 2.5, 3]]), up
    # 2x from 4 to 8: out pixel 1 -> src 1*3/7.
    assert np.isclose((interp_matrix(4, 8) @ np.arange(4.0))[1], 3 / 7)

    # im2col conv vs a naive loop.
    rng = np.random.default_rng(0)
    x, wt = rng.normal(size=(3, 5, 6)), rng.normal(size=(4, 3, 3, 3))
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    naive = np.zeros((4, 5, 6))
    for o in range(4):
        for i in range(5):
            for j in range(6):
                naive[o, i, j] = np.sum(wt[o] * xp[:, i : i + 3, j : j + 3])
    assert np.allclose(conv3x3(x, wt), naive)
    assert np.allclose(maxpool(np.arange(16.0).reshape(1, 4, 4), 2)[0], [[5, 7], [13, 15]])
    print("unit checks ok")

    if weights_path:
        weights = load_safetensors(weights_path)
        for h, w in [(20, 24), (50, 70), (64, 96), (120, 160)]:
            img = rng.uniform(size=(1, 3, h, w)).astype(np.float32)
            t0 = time.perf_counter()
            dense, score = alike_forward(weights, img)
            dt = time.perf_counter() - t0
            norms = np.linalg.norm(dense[0].astype(np.float64), axis=0)
            assert dense.shape[2:] == score.shape[2:] == (h, w) and score.shape[1] == 1
            assert np.allclose(norms, 1.0, atol=1e-5), (norms.min(), norms.max())
            assert np.all((score >= 0) & (score <= 1)) and np.isfinite(dense).all()
            print(f"{h}x{w}: dense {dense.shape} score [{score.min():.3g}, {score.max():.3g}] {dt:.3f}s")
        # Internal zero padding == padding by hand: 50x70 vs the same pixels inside a
        # zero 64x96 image (a multiple of 32, so not padded again), cropped back.
        small = rng.uniform(size=(1, 3, 50, 70)).astype(np.float32)
        big = np.zeros((1, 3, 64, 96), np.float32)
        big[:, :, :50, :70] = small
        (ds, ss), (db, sb) = alike_forward(weights, small), alike_forward(weights, big)
        assert np.allclose(ds, db[:, :, :50, :70], atol=1e-6) and np.allclose(ss, sb[:, :, :50, :70], atol=1e-6)
        # BN folded into the conv (W' = W*s, b' = beta - mean*s) must give the same output.
        folded = {k: v for k, v in weights.items() if ".bn" not in k}
        for k in [k for k in weights if ".bn" in k and k.endswith(".running_var")]:
            bn = k[: -len(".running_var")]
            conv = bn.replace(".bn", ".conv")
            sc = weights[f"{bn}.weight"].astype(np.float64) / np.sqrt(weights[k].astype(np.float64) + BN_EPS)
            folded[f"{conv}.weight"] = weights[f"{conv}.weight"] * sc[:, None, None, None]
            folded[f"{conv}.bias"] = weights[f"{bn}.bias"] - weights[f"{bn}.running_mean"] * sc
        df, sf = alike_forward(folded, small)
        assert np.allclose(df, ds, atol=1e-5) and np.allclose(sf, ss, atol=1e-5)
    print("self-test ok")


def main(argv):
    if argv and argv[0] == "--self-test":
        _self_test(argv[1] if len(argv) > 1 else None)
        return 0
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    weights_path, image_path, out_path = argv
    dense, score = alike_forward(load_safetensors(weights_path), np.load(image_path).astype(np.float64))
    np.savez(out_path, dense=dense, score=score)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
