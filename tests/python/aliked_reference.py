#!/usr/bin/env python3
"""Independent numpy reference of ALIKED inference (t16 / n16 / n16rot / n32), for parity tests.

Usage:
    python tests/python/aliked_reference.py --pth WEIGHTS.pth|.safetensors --image IMG.png|IMG.npy
            --out OUT.npz [--keypoints K.npy] [--top-k N | --threshold T] [--n-limit L]
            [--patches fallback|custom-op] [--no-roundtrip]
    python tests/python/aliked_reference.py --score-map S.npy --out OUT.npz [DKD options]
    python tests/python/aliked_reference.py --self-test [WEIGHTS.pth]

IMG.npy is float [1,3,H,W], [3,H,W] or [H,W,3] RGB in [0,1]; a .png/.jpg is read with
Pillow as RGB and divided by 255 in float32 (torchvision ToTensor). K.npy is float [N,2]
(x, y) in pixels, (0,0) the centre of the top-left pixel, (W-1,H-1) that of the
bottom-right one (the reference's normalisation x_n = 2x/(W-1) - 1 is align_corners=True).

OUT.npz (all float32 unless noted):
    dense            [D,H,W]  unit-L2 dense descriptor map, cropped back to H x W
    score            [H,W]    sigmoid score map, cropped back to H x W
    descriptors      [N,D]    SDDH descriptors at --keypoints (only with --keypoints)
    offsets          [N,M,2]  their SDDH sample offsets (dx, dy) in pixels, after the clamp
    keypoints        [K,2]    DKD keypoints (x, y) in pixels: NMS pixel + soft-argmax residual
    keypoints_normalised [K,2] the same in [-1,1], float32 arithmetic as the reference does it
    scores           [K]      DKD scores (score map sampled bilinearly at the keypoints)
    dispersity       [K]      DKD score dispersity
    dkd_descriptors  [K,D]    SDDH descriptors at the DKD keypoints (what ALIKED.forward returns)
    dkd_offsets      [K,M,2]

--score-map S.npy ([H,W] or [1,1,H,W]) runs DKD alone on that map (no network; --pth and
--image are then optional and, if given, only add dense/score/descriptors), so that a
port's DKD can be checked on the very map it saw.

DKD: --top-k N > 0 takes the N best NMS maxima (ties broken by raster index); otherwise
threshold mode: NMS maxima with score > --threshold (default 0.2; if none, or T <= 0,
> the mean of the score map), raster order, at most --n-limit (default 5000) of the best.

The network is computed in float64, so that the reference adds no float32 rounding noise
of its own. What the reference does in float32 and where it matters for a discrete choice
or a position is mirrored in float32: the keypoint round trip pixel -> [-1,1] -> pixel
(SDDH's `.long()` patch position can drop by one where the round trip lands just below an
integer), and the grid_sample normalisation of the SDDH / DKD sample positions.
--no-roundtrip skips all of that and uses the pixel coordinates as given.

SDDH patches: `fallback` (default) is what nets/blocks.py runs when its compiled custom op
is absent (the LightGlue get_patches): with p the `.long()` keypoint, the top-left corner
trunc(p - 0.5) (so p - 1, but 0 for p = 0) clamped to
[0, W-1-K] x [0, H-1-K], so a patch is shifted inwards at the border and never holds the
last row/column. `custom-op` is the compiled get_patches: the K x K window at p - 1 with
zeros outside the map.

Checked against the PyTorch original (Shiaoming/ALIKED nets/, torchvision deform_conv2d) on
two real images of 333x251 and 301x203, all four checkpoints: torch in float64 agrees to
~1e-14 everywhere; torch in float32 differs by its own rounding (dense <= 2e-6, score
<= 1.3e-5, descriptors <= 4.5e-6, DKD keypoints <= 2 float32 ulps of [-1,1]).

Only numpy is needed (+ Pillow for image files). The .pth is read with a restricted
unpickler that resolves nothing but OrderedDict, torch._utils._rebuild_tensor_v2 /
_rebuild_parameter and the storage type names, and calls no other global.
"""
import argparse
import collections
import io
import json
import pickle
import struct
import sys
import time
import zipfile

import numpy as np

BN_EPS = 1e-5
SELU_ALPHA = 1.6732632423543772848170429916717
SELU_SCALE = 1.0507009873554804934193349852946
DKD_RADIUS = 2
DKD_TEMPERATURE = 0.1
F32 = np.float32

# ---------------------------------------------------------------- weights

_STORAGES = {"FloatStorage": "<f4", "DoubleStorage": "<f8", "HalfStorage": "<f2", "LongStorage": "<i8",
             "IntStorage": "<i4", "ByteStorage": "u1", "BoolStorage": "?"}


class _StorageType(str):
    pass


def _rebuild_tensor(storage, offset, shape, stride, *_rest):
    arr, = storage  # a 1-tuple, so that the unpickler never treats it as a callable/state
    shape, stride = tuple(shape), tuple(stride)
    if not shape:
        return arr[offset].copy()
    if offset < 0 or offset + sum((d - 1) * s for d, s in zip(shape, stride)) >= arr.size:
        raise ValueError(f"tensor view {shape}/{stride}@{offset} exceeds its storage of {arr.size}")
    view = np.lib.stride_tricks.as_strided(arr[offset:], shape, [s * arr.itemsize for s in stride], writeable=False)
    return view.copy()


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, data, read_storage):
        super().__init__(io.BytesIO(data))
        self._read = read_storage

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if (module, name) == ("torch._utils", "_rebuild_parameter"):
            return lambda data, *_: data
        if module == "torch" and name in _STORAGES:
            return _StorageType(name)
        raise pickle.UnpicklingError(f"forbidden global {module}.{name}")

    def persistent_load(self, pid):
        kind, stype, key, _location, numel = pid
        if kind != "storage" or not isinstance(stype, _StorageType):
            raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")
        return (self._read(str(stype), str(key), int(numel)),)


def load_pth(path):
    """torch.save zip archive -> {name: np.ndarray}."""
    out = {}
    with zipfile.ZipFile(path) as z:
        pkl = [n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise ValueError(f"{path}: expected one data.pkl, found {pkl}")
        prefix = pkl[0][: -len("data.pkl")]

        def read(stype, key, numel):
            arr = np.frombuffer(z.read(f"{prefix}data/{key}"), dtype=np.dtype(_STORAGES[stype]))
            if arr.size != numel:
                raise ValueError(f"storage {key}: {arr.size} elements, the pickle says {numel}")
            return arr

        sd = _RestrictedUnpickler(z.read(pkl[0]), read).load()
    for name, t in sd.items():
        if isinstance(t, np.ndarray) and t.dtype.kind == "f":
            out[name] = t.astype(np.float32)
    return out


def load_safetensors(path):
    with open(path, "rb") as f:
        blob = f.read()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__" or info["dtype"] != "F32":
            continue
        b, e = info["data_offsets"]
        out[name] = np.frombuffer(blob[8 + n + b : 8 + n + e], "<f4").reshape(info["shape"]).astype(np.float32)
    return out


def load_weights(path):
    return load_safetensors(path) if str(path).endswith(".safetensors") else load_pth(path)


def config_of(p):
    """(c1, c2, c3, c4, dim, K, M) from the tensor shapes."""
    c = [p[f"block{k}.conv1.weight" if k < 3 else f"block{k}.conv1.regular_conv.weight"].shape[0] for k in (1, 2, 3, 4)]
    dim = p["desc_head.sf_conv.weight"].shape[0]
    return (*c, dim, p["desc_head.offset_conv.0.weight"].shape[-1], p["desc_head.agg_weights"].shape[0])


# ---------------------------------------------------------------- layers ([C,H,W] float64)

def selu(x):
    return SELU_SCALE * np.where(x > 0, x, SELU_ALPHA * np.expm1(np.minimum(x, 0.0)))


def sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _w(a):
    return np.asarray(a, dtype=np.float64)


def conv3x3(x, w, b=None):
    """3x3 conv, zero padding 1, stride 1."""
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    cols = np.lib.stride_tricks.sliding_window_view(xp, (3, 3), axis=(1, 2))  # [C,H,W,3,3]
    y = np.tensordot(_w(w), cols, axes=([1, 2, 3], [0, 3, 4]))
    return y if b is None else y + _w(b)[:, None, None]


def conv1x1(x, w, b=None):
    y = np.tensordot(_w(w)[:, :, 0, 0], x, axes=(1, 0))
    return y if b is None else y + _w(b)[:, None, None]


def bilinear(x, py, px):
    """x [C,H,W] sampled at float positions (py, px) (any equal shapes S) -> [C,*S]; each of the
    four neighbours outside the map contributes zero (grid_sample padding 'zeros', torchvision
    deform_conv2d)."""
    _, h, w = x.shape
    y0, x0 = np.floor(py), np.floor(px)
    fy, fx = py - y0, px - x0
    y0, x0 = y0.astype(np.int64), x0.astype(np.int64)
    out = 0.0
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            yy, xx = y0 + dy, x0 + dx
            ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
            v = x[:, np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)]
            out = out + v * (wy * wx * ok)
    return out


def deform_conv3x3(x, w, offset, b=None):
    """torchvision.ops.deform_conv2d, 3x3, stride 1, padding 1, one offset group, no mask:
    tap k = 3i+j of output pixel (y, x) reads x bilinearly at
    (y + i - 1 + offset[2k], x + j - 1 + offset[2k+1])."""
    c, h, wd = x.shape
    ys, xs = np.mgrid[0:h, 0:wd].astype(np.float64)
    cols = np.empty((c, 9, h, wd))
    for k in range(9):
        i, j = divmod(k, 3)
        cols[:, k] = bilinear(x, ys + (i - 1) + offset[2 * k], xs + (j - 1) + offset[2 * k + 1])
    y = np.tensordot(_w(w).reshape(w.shape[0], c, 9), cols, axes=([1, 2], [0, 1]))
    return y if b is None else y + _w(b)[:, None, None]


def batchnorm(x, p, name):
    if f"{name}.running_var" not in p:  # BN folded into the conv by an importer
        return x
    g, b, m, v = (_w(p[f"{name}.{k}"]) for k in ("weight", "bias", "running_mean", "running_var"))
    s = g / np.sqrt(v + BN_EPS)
    return (x - m[:, None, None]) * s[:, None, None] + b[:, None, None]


def avgpool(x, k):
    c, h, w = x.shape
    return x.reshape(c, h // k, k, w // k, k).mean(axis=(2, 4))


def interp_matrix(n_in, n_out):
    """[n_out, n_in] weights of 1-D linear interpolation with align_corners=True."""
    src = np.arange(n_out) * ((n_in - 1) / (n_out - 1)) if n_out > 1 else np.zeros(n_out)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    f = src - i0
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.arange(n_out), i0), 1.0 - f)
    np.add.at(m, (np.arange(n_out), i1), f)
    return m


def upsample(x, factor):
    _, h, w = x.shape
    my, mx = interp_matrix(h, h * factor), interp_matrix(w, w * factor)
    return np.einsum("oh,chw,pw->cop", my, x, mx, optimize=True)


def pad_amounts(h, w, div=32):
    """InputPadder: (top, bottom, left, right), pad//2 before, the rest after."""
    ph, pw = (-h) % div, (-w) % div
    return ph // 2, ph - ph // 2, pw // 2, pw - pw // 2


# ---------------------------------------------------------------- network

def conv_bn(x, p, block, k, deformable):
    name = f"{block}.conv{k}"
    if deformable:
        _, h, w = x.shape
        off = conv3x3(x, p[f"{name}.offset_conv.weight"], p[f"{name}.offset_conv.bias"])
        lim = max(h, w) / 4.0
        off = np.clip(off, -lim, lim)
        y = deform_conv3x3(x, p[f"{name}.regular_conv.weight"], off, p.get(f"{name}.regular_conv.bias"))
    else:
        y = conv3x3(x, p[f"{name}.weight"], p.get(f"{name}.bias"))
    return batchnorm(y, p, f"{block}.bn{k}")


def conv_block(x, p, block):
    return selu(conv_bn(selu(conv_bn(x, p, block, 1, False)), p, block, 2, False))


def res_block(x, p, block, deformable):
    y = conv_bn(selu(conv_bn(x, p, block, 1, deformable)), p, block, 2, deformable)
    return selu(y + conv1x1(x, p[f"{block}.downsample.weight"], p[f"{block}.downsample.bias"]))


def dense_maps(p, image):
    """image [3,H,W] in [0,1] -> (dense [D,H,W], score [H,W]) float64."""
    _, h, w = image.shape
    t, b, l, r = pad_amounts(h, w)
    x = np.pad(np.asarray(image, np.float64), ((0, 0), (t, b), (l, r)), mode="edge")
    x1 = conv_block(x, p, "block1")
    x2 = res_block(avgpool(x1, 2), p, "block2", False)
    x3 = res_block(avgpool(x2, 4), p, "block3", True)
    x4 = res_block(avgpool(x3, 4), p, "block4", True)
    f = [selu(conv1x1(xk, p[f"conv{k}.weight"], p.get(f"conv{k}.bias"))) for k, xk in enumerate((x1, x2, x3, x4), 1)]
    y = np.concatenate([f[0], upsample(f[1], 2), upsample(f[2], 8), upsample(f[3], 32)], axis=0)
    s = selu(conv1x1(y, p["score_head.0.weight"], p.get("score_head.0.bias")))
    s = selu(conv3x3(s, p["score_head.2.weight"], p.get("score_head.2.bias")))
    s = selu(conv3x3(s, p["score_head.4.weight"], p.get("score_head.4.bias")))
    s = sigmoid(conv3x3(s, p["score_head.6.weight"], p.get("score_head.6.bias")))[0]
    d = y / np.maximum(np.linalg.norm(y, axis=0, keepdims=True), 1e-12)
    hp, wp = x.shape[1:]
    return d[:, t : hp - b, l : wp - r], s[t : hp - b, l : wp - r]


# ---------------------------------------------------------------- keypoint coordinates

def normalise_f32(xy, w, h):
    """Pixels -> [-1,1] as DKD does it in float32: xy / [W-1, H-1] * 2 - 1."""
    wh = np.array([w - 1, h - 1], F32)
    return (np.asarray(xy, F32) / wh) * F32(2) - F32(1)


def denormalise_f32(xy_n, w, h):
    """[-1,1] -> pixels as SDDH does it in float32: (kpts / 2 + 0.5) * [W-1, H-1]."""
    wh = np.array([w - 1, h - 1], F32)
    return (np.asarray(xy_n, F32) / F32(2) + F32(0.5)) * wh


def grid_positions_f32(pos, w, h):
    """pixel -> 2 pos / wh - 1 -> grid_sample's ((g + 1) / 2) (size - 1), all float32."""
    wh = np.array([w - 1, h - 1], F32)
    g = (F32(2) * np.asarray(pos, F32)) / wh - F32(1)
    return ((g + F32(1)) / F32(2)) * wh


# ---------------------------------------------------------------- SDDH

def sddh(p, dense, kpts, roundtrip=True, patches="fallback", normalised=False):
    """dense [C,H,W] (float64, cropped), kpts [N,2] (x, y) in pixels, or in [-1,1] if `normalised`
    (what ALIKED.forward passes) -> (descriptors [N,C], offsets [N,M,2])."""
    c, h, w = dense.shape
    n = len(kpts)
    w0, b0 = _w(p["desc_head.offset_conv.0.weight"]), _w(p["desc_head.offset_conv.0.bias"])
    w2, b2 = _w(p["desc_head.offset_conv.2.weight"])[:, :, 0, 0], _w(p["desc_head.offset_conv.2.bias"])
    agg, sf = _w(p["desc_head.agg_weights"]), _w(p["desc_head.sf_conv.weight"])[:, :, 0, 0]
    m, k = agg.shape[0], w0.shape[-1]
    if n == 0:
        return np.zeros((0, c)), np.zeros((0, m, 2))
    kpts = np.asarray(kpts, np.float64).reshape(n, 2)
    if normalised:
        kp = denormalise_f32(kpts, w, h)  # float32, as SDDH sees it
    elif roundtrip:
        kp = denormalise_f32(normalise_f32(kpts, w, h), w, h)
    else:
        kp = kpts
    ip = np.trunc(kp).astype(np.int64)  # .long(): truncation towards zero
    r = np.arange(k)
    if patches == "fallback":
        corner = np.trunc(ip.astype(F32) - F32(k / 2) + F32(1)).astype(np.int64)
        cx = np.clip(corner[:, 0], 0, w - 1 - k)
        cy = np.clip(corner[:, 1], 0, h - 1 - k)
        patch = dense[:, cy[:, None, None] + r[None, :, None], cx[:, None, None] + r[None, None, :]]  # [C,N,K,K]
    elif patches == "custom-op":
        lo = (k - 1) // 2
        yy = ip[:, 1, None, None] - lo + r[None, :, None]
        xx = ip[:, 0, None, None] - lo + r[None, None, :]
        ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
        patch = dense[:, np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)] * ok
    else:
        raise ValueError(f"unknown patch mode {patches!r}")
    o = np.tensordot(patch, w0, axes=([0, 2, 3], [1, 2, 3])) + b0  # [N,2M]
    o = selu(o) @ w2.T + b2
    lim = max(h, w) / 4.0
    o = np.clip(o, -lim, lim)
    offsets = np.stack([o[:, :m], o[:, m:]], axis=-1)  # [N,M,(dx,dy)]
    pos = np.asarray(kp, np.float64)[:, None, :] + offsets
    if roundtrip:
        pos = grid_positions_f32(pos.astype(F32), w, h).astype(np.float64)
    feats = bilinear(dense, pos[..., 1], pos[..., 0])  # [C,N,M]
    feats = selu(np.einsum("dc,cnm->ndm", sf, feats))  # sf_conv (1x1, no bias) + SELU: [N,C,M]
    desc = np.einsum("ncm,mcd->nd", feats, agg)
    desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    return desc, offsets


# ---------------------------------------------------------------- DKD

def _maxpool_same(x, r):
    xp = np.pad(x, r, constant_values=-np.inf)
    return np.lib.stride_tricks.sliding_window_view(xp, (2 * r + 1, 2 * r + 1)).max(axis=(2, 3))


def simple_nms(scores, r):
    zeros = np.zeros_like(scores)
    max_mask = scores == _maxpool_same(scores, r)
    for _ in range(2):
        supp = _maxpool_same(max_mask.astype(np.float64), r) > 0
        supp_scores = np.where(supp, zeros, scores)
        new_max = supp_scores == _maxpool_same(supp_scores, r)
        max_mask = max_mask | (new_max & ~supp)
    return np.where(max_mask, scores, zeros)


def dkd(score, top_k=-1, scores_th=0.2, n_limit=5000, roundtrip=True):
    """score [H,W] -> (keypoints [K,2] pixels, normalised [K,2] float32, scores [K], dispersity [K])."""
    h, w = score.shape
    rad = DKD_RADIUS
    nms = simple_nms(score, rad)
    nms[:rad, :], nms[:, :rad], nms[h - rad :, :], nms[:, w - rad :] = 0, 0, 0, 0
    flat = nms.reshape(-1)
    if top_k > 0:
        idx = np.argsort(-flat, kind="stable")[:top_k]
    else:
        mask = flat > scores_th if scores_th > 0 else None
        if mask is None or not mask.any():
            mask = flat > score.mean()
        idx = np.nonzero(mask)[0]
        if len(idx) > n_limit:
            idx = idx[np.argsort(-score.reshape(-1)[idx], kind="stable")[:n_limit]]
    ixy = np.stack([idx % w, idx // w], axis=1)  # (x, y)
    sp = np.pad(score, rad)
    d = np.arange(-rad, rad + 1)
    patch = sp[ixy[:, 1, None, None] + rad + d[None, :, None], ixy[:, 0, None, None] + rad + d[None, None, :]]
    patch = patch.reshape(len(idx), -1)  # tap 5i+j is (dy, dx) = (i-2, j-2)
    grid = np.stack(np.meshgrid(d, d, indexing="xy"), axis=-1).reshape(-1, 2).astype(np.float64)  # (dx, dy)
    e = np.exp((patch - patch.max(axis=1, keepdims=True)) / DKD_TEMPERATURE)
    res = e @ grid / e.sum(axis=1, keepdims=True)
    disp = (e * (((grid[None] - res[:, None]) / rad) ** 2).sum(-1)).sum(1) / e.sum(1)
    kpts = ixy + res
    if roundtrip:
        kn = normalise_f32(ixy.astype(F32) + res.astype(F32), w, h)
        at = ((kn + F32(1)) / F32(2)) * np.array([w - 1, h - 1], F32)  # grid_sample's source index
    else:
        kn, at = normalise_f32(kpts, w, h), kpts
    at = np.asarray(at, np.float64)
    kscore = bilinear(score[None], at[:, 1], at[:, 0])[0]
    return kpts, kn, kscore, disp


# ---------------------------------------------------------------- driver

def load_image(path):
    if str(path).endswith(".npy"):
        a = np.load(path).astype(np.float64)
        if a.ndim == 4:
            a = a[0]
        if a.shape[0] != 3 and a.shape[-1] == 3:
            a = a.transpose(2, 0, 1)
        assert a.ndim == 3 and a.shape[0] == 3, a.shape
        return a
    from PIL import Image

    a = np.asarray(Image.open(path).convert("RGB"))
    return (a.astype(F32) / F32(255)).transpose(2, 0, 1).astype(np.float64)


def run(p, image, keypoints=None, top_k=-1, scores_th=0.2, n_limit=5000, roundtrip=True, patches="fallback",
        score_map=None):
    dense, score = dense_maps(p, image)
    out = {"dense": dense.astype(F32), "score": score.astype(F32)}
    if keypoints is not None:
        desc, off = sddh(p, dense, keypoints, roundtrip, patches)
        out["descriptors"], out["offsets"] = desc.astype(F32), off.astype(F32)
    assert score_map is None or score_map.shape == score.shape, (score_map.shape, score.shape)
    kpts, kn, ks, disp = dkd(score if score_map is None else score_map, top_k, scores_th, n_limit, roundtrip)
    out.update(keypoints=kpts.astype(F32), keypoints_normalised=kn.astype(F32), scores=ks.astype(F32),
               dispersity=disp.astype(F32))
    # ALIKED.forward hands SDDH the normalised float32 keypoints of DKD.
    if roundtrip:
        desc, off = sddh(p, dense, kn, True, patches, normalised=True)
    else:
        desc, off = sddh(p, dense, kpts, False, patches)
    out["dkd_descriptors"], out["dkd_offsets"] = desc.astype(F32), off.astype(F32)
    return out


# ---------------------------------------------------------------- self-test

def _self_test(path=None):
    rng = np.random.default_rng(0)
    # padding: pad//2 before, the rest after
    assert pad_amounts(251, 333) == (2, 3, 9, 10) and pad_amounts(64, 96) == (0, 0, 0, 0)
    assert pad_amounts(20, 33) == (6, 6, 15, 16)
    # align_corners interpolation
    assert np.allclose(interp_matrix(2, 3) @ [0.0, 1.0], [0, 0.5, 1])
    assert np.allclose(interp_matrix(1, 4) @ [7.0], 7) and np.isclose((interp_matrix(4, 8) @ np.arange(4.0))[1], 3 / 7)
    # bilinear: exact at pixels, zeros outside, linear ramp into the zero border
    x = rng.normal(size=(2, 4, 5))
    assert np.allclose(bilinear(x, np.array([1.0, 3.0]), np.array([2.0, 4.0])), x[:, [1, 3], [2, 4]])
    assert np.allclose(bilinear(x, np.array([-0.25]), np.array([0.0]))[:, 0], 0.75 * x[:, 0, 0])
    assert np.allclose(bilinear(x, np.array([-1.0, 4.0]), np.array([0.0, 1.0])), 0)
    # deformable conv: zero offsets = conv; an offset (0, +1) everywhere = conv of the shifted map
    # (but for the first column, where the shifted map's zero padding holds x[:, :, 0])
    wt = rng.normal(size=(3, 2, 3, 3))
    assert np.allclose(deform_conv3x3(x, wt, np.zeros((18, 4, 5))), conv3x3(x, wt))
    off = np.zeros((18, 4, 5))
    off[1::2] = 1.0
    shifted = np.concatenate([x[:, :, 1:], np.zeros((2, 4, 1))], axis=2)
    assert np.allclose(deform_conv3x3(x, wt, off)[:, :, 1:], conv3x3(shifted, wt)[:, :, 1:])  # col 0 reads x[:, :, 0]
    off[0::2], off[1::2] = 0.5, 0.0  # tap k reads (dy, dx) = (offset[2k], offset[2k+1])
    half = 0.5 * (x + np.concatenate([x[:, 1:], np.zeros((2, 1, 5))], axis=1))
    assert np.allclose(deform_conv3x3(x, wt, off)[:, 1:], conv3x3(half, wt)[:, 1:])
    # NMS keeps isolated maxima, drops their neighbours; DKD's soft-argmax is 0 on a symmetric peak
    s = np.zeros((9, 9))
    s[4, 4], s[4, 5], s[3, 4], s[5, 4], s[4, 3] = 0.9, 0.5, 0.5, 0.5, 0.5
    assert np.array_equal(np.argwhere(simple_nms(s, 2)), [[4, 4]])
    k, kn, ks, _ = dkd(s, top_k=1)
    assert np.allclose(k, [[4, 4]]) and np.allclose(kn, [[0, 0]]) and np.isclose(ks[0], 0.9)
    s[4, 3] = 0.3
    k, *_ = dkd(s, top_k=1)
    assert k[0, 0] > 4 and k[0, 1] == 4
    # the round trip of integer pixels: how often .long() drops one below
    px = np.arange(0, 333, dtype=np.float64)
    back = denormalise_f32(normalise_f32(np.stack([px, px], 1), 333, 251), 333, 251)
    print(f"round trip: {int((np.trunc(back[:, 0]) < px).sum())}/333 integer x in a 333-wide map land below")
    print("unit checks ok")
    if path:
        p = load_weights(path)
        print("config (c1, c2, c3, c4, dim, K, M):", config_of(p))
        for h, w in [(20, 33), (64, 96), (75, 101)]:
            img = rng.uniform(size=(3, h, w))
            t0 = time.perf_counter()
            kp = np.array([[0, 0], [w - 1, h - 1], [0.4, h - 1.5], [w / 2, h / 3]])
            out = run(p, img, keypoints=kp, top_k=20)
            dt = time.perf_counter() - t0
            assert out["dense"].shape[1:] == out["score"].shape == (h, w)
            assert np.allclose(np.linalg.norm(out["dense"].astype(np.float64), axis=0), 1, atol=1e-5)
            assert np.allclose(np.linalg.norm(out["descriptors"].astype(np.float64), axis=1), 1, atol=1e-5)
            assert np.all((out["score"] >= 0) & (out["score"] <= 1))
            assert len(out["keypoints"]) == 20 and np.all(out["keypoints"] >= 0)
            # descriptors at the DKD keypoints = descriptors at those keypoints given in pixels
            again, _ = sddh(p, dense_maps(p, img)[0], out["keypoints"].astype(np.float64))
            print(f"{h}x{w}: {dt:.2f}s, score [{out['score'].min():.3f}, {out['score'].max():.3f}],"
                  f" dkd vs pixel-given descriptors {np.abs(again - out['dkd_descriptors']).max():.1e}")
    print("self-test ok")


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--self-test", nargs="?", const="", metavar="WEIGHTS")
    ap.add_argument("--pth", help="ALIKED checkpoint (.pth, or .safetensors with the same names)")
    ap.add_argument("--image")
    ap.add_argument("--out")
    ap.add_argument("--keypoints", help="[N,2] (x, y) pixels .npy")
    ap.add_argument("--top-k", type=int, default=-1)
    ap.add_argument("--threshold", type=float, default=0.2)
    ap.add_argument("--n-limit", type=int, default=5000)
    ap.add_argument("--patches", choices=("fallback", "custom-op"), default="fallback")
    ap.add_argument("--no-roundtrip", action="store_true")
    ap.add_argument("--score-map", help="[H,W] .npy: run DKD on this map instead of the computed one")
    a = ap.parse_args(argv)
    if a.self_test is not None:
        _self_test(a.self_test or None)
        return 0
    if a.score_map and a.out and not (a.pth or a.image):
        s = np.load(a.score_map).astype(np.float64)
        kpts, kn, ks, disp = dkd(s.reshape(s.shape[-2:]), a.top_k, a.threshold, a.n_limit, not a.no_roundtrip)
        np.savez(a.out, keypoints=kpts.astype(F32), keypoints_normalised=kn.astype(F32), scores=ks.astype(F32),
                 dispersity=disp.astype(F32))
        return 0
    if not (a.pth and a.image and a.out):
        ap.error("--pth, --image and --out are needed (or --score-map and --out)")
    p = load_weights(a.pth)
    kp = np.load(a.keypoints).astype(np.float64).reshape(-1, 2) if a.keypoints else None
    s = np.load(a.score_map).astype(np.float64) if a.score_map else None
    t0 = time.perf_counter()
    out = run(p, load_image(a.image), kp, a.top_k, a.threshold, a.n_limit, not a.no_roundtrip, a.patches,
              score_map=None if s is None else s.reshape(s.shape[-2:]))
    print(f"aliked_reference: {time.perf_counter() - t0:.2f}s, {len(out['keypoints'])} DKD keypoints", file=sys.stderr)
    np.savez(a.out, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
