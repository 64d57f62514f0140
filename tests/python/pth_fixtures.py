#!/usr/bin/env python3
"""Write small torch.save-format checkpoints (good and hostile) without torch.

Usage:
    python tests/pth_fixtures.py OUT_DIR          # write the fixtures + expected.json, then verify them
    python tests/pth_fixtures.py --inspect F.pth  # opcodes/globals/entries of any .pth, safely

The pickles are written opcode by opcode the way CPython's protocol-2 pickler
does for a torch state dict (memo BINPUT after every object, BINGET for repeats),
and the zip mimics torch's writer: stored entries, data descriptors (local headers
carry zero sizes, so a reader must use the central directory) and 64-byte aligned
entry data ("FB" padding extra field). Loading uses a restricted Unpickler that
never imports torch and never calls an unknown global; it only names it.
"""
import collections
import io
import json
import pickle
import pickletools
import random
import shlex
import struct
import sys
import zipfile
from pathlib import Path

# ---------------------------------------------------------------- pickle writer


class Pickle:
    """Protocol-2 opcode emitter with CPython-like memoisation."""

    def __init__(self):
        self.out = bytearray(b"\x80\x02")  # PROTO 2
        self.memo = {}

    def _put(self, key=None):
        idx = len(self.memo)
        self.memo[key if key is not None else ("anon", idx)] = idx
        self.out += b"q" + bytes([idx]) if idx < 256 else b"r" + struct.pack("<I", idx)

    def _get(self, key):
        idx = self.memo.get(key)
        if idx is None:
            return False
        self.out += b"h" + bytes([idx]) if idx < 256 else b"j" + struct.pack("<I", idx)
        return True

    def op(self, code):  # raw opcode(s): MARK "(", TUPLE "t", REDUCE "R", SETITEMS "u", ...
        self.out += code
        return self

    def glob(self, module, name):
        if not self._get(("g", module, name)):
            self.out += b"c" + f"{module}\n{name}\n".encode()
            self._put(("g", module, name))

    def str(self, s):
        if not self._get(("s", s)):
            b = s.encode()
            self.out += b"X" + struct.pack("<I", len(b)) + b
            self._put(("s", s))

    def int(self, n):
        if 0 <= n < 256:
            self.out += b"K" + bytes([n])
        elif 0 <= n < 65536:
            self.out += b"M" + struct.pack("<H", n)
        elif -(2**31) <= n < 2**31:
            self.out += b"J" + struct.pack("<i", n)
        else:  # LONG1, as pickle does for e.g. 10**12
            b = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
            self.out += b"\x8a" + bytes([len(b)]) + b

    def tuple(self, items):
        if not items:
            self.out += b")"  # the empty tuple is a singleton: not memoised
            return
        if len(items) > 3:
            self.out += b"("  # MARK ... TUPLE; shorter ones use TUPLE1/2/3
        for it in items:
            if isinstance(it, int):
                self.int(it)
            else:
                self.str(it)
        self.out += {1: b"\x85", 2: b"\x86", 3: b"\x87"}.get(len(items), b"t")
        self._put()

    def ordered_dict(self):  # OrderedDict(): GLOBAL + EMPTY_TUPLE + REDUCE
        self.glob("collections", "OrderedDict")
        self.out += b")R"
        self._put()

    def tensor(self, t):
        """torch._utils._rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())."""
        self.glob("torch._utils", "_rebuild_tensor_v2")
        self.out += b"(("  # MARK args, MARK persistent id tuple
        self.str("storage")
        self.glob("torch", t["storage_type"])
        self.str(t["key"])
        self.str("cpu")
        self.int(t["numel"])
        self.out += b"t"
        self._put()
        self.out += b"Q"  # BINPERSID
        self.int(t["offset"])
        self.tuple(t["shape"])
        self.tuple(t["stride"])
        self.out += b"\x89"  # NEWFALSE: requires_grad
        self.ordered_dict()  # backward_hooks
        self.out += b"t"
        self._put()
        self.out += b"R"
        self._put()

    def state_dict(self, items, metadata=None, extra=None):
        """items: [(name, tensor spec)]; extra: callable(self) emitting one more key+value."""
        self.ordered_dict()
        single = len(items) + bool(extra) == 1  # pickle uses SETITEM, not MARK..SETITEMS, for one item
        self.out += b"" if single else b"("
        for name, t in items:
            self.str(name)
            self.tensor(t)
        if extra:
            extra(self)
        self.out += b"s" if single else b"u"
        if metadata is not None:  # state_dict._metadata, set via BUILD like torch does
            self.out += b"}"
            self._put()
            self.str("_metadata")
            self.ordered_dict()
            self.out += b"("
            for mod in metadata:
                self.str(mod)
                self.out += b"}"
                self._put()
                self.str("version")
                self.int(1)
                self.out += b"s"
            self.out += b"us"  # SETITEMS into _metadata, SETITEM into the state dict
            self.out += b"b"  # BUILD
        self.out += b"."
        return bytes(self.out)


def evil_call(module, name, arg):
    """Emitter for a state-dict value that calls module.name(arg) on a naive load."""

    def emit(p):
        p.str("evil")
        p.glob(module, name)
        p.str(arg)
        p.out += b"\x85"  # TUPLE1
        p._put()
        p.out += b"R"
        p._put()

    return emit


# ---------------------------------------------------------------- zip writer


class _NoSeek(io.RawIOBase):
    """File wrapper with tell() but no seek(): zipfile then writes data descriptors, like torch."""

    def __init__(self, f):
        self.f, self.pos = f, 0

    def writable(self):
        return True

    def write(self, b):
        self.pos += len(b)
        return self.f.write(b)

    def tell(self):
        return self.pos

    def seek(self, *a):
        raise OSError("not seekable")


def write_torch_zip(path, prefix, records):
    """records: [(name under prefix, bytes)] in torch's order, each entry's data 64-aligned."""
    with open(path, "wb") as raw:
        sink = _NoSeek(raw)
        with zipfile.ZipFile(sink, "w", zipfile.ZIP_STORED) as z:
            for name, data in records:
                info = zipfile.ZipInfo(f"{prefix}/{name}", date_time=(1980, 1, 1, 0, 0, 0))
                pad = -(sink.tell() + 30 + len(info.filename.encode()) + 4) % 64
                info.extra = b"FB" + struct.pack("<H", pad) + b"Z" * pad
                z.writestr(info, data)


def checkpoint(path, prefix, tensors, storages, newer=True, metadata=None, extra=None):
    """tensors: [(name, spec)]; storages: {key: bytes}."""
    records = [("data.pkl", Pickle().state_dict(tensors, metadata, extra))]
    if newer:
        records.append(("byteorder", b"little"))
    records += [(f"data/{k}", storages[k]) for k in sorted(storages)]  # torch sorts keys as strings
    records.append(("version", b"3\n"))
    if newer:
        records.append((".data/serialization_id", b"0123456789012345678901234567890123456789"))
    write_torch_zip(path, prefix, records)


def f32(*v):
    return struct.pack(f"<{len(v)}f", *v)


def spec(key, storage_type, numel, offset, shape, stride):
    return dict(key=key, storage_type=storage_type, numel=numel, offset=offset, shape=shape, stride=stride)


# ---------------------------------------------------------------- the fixtures

GOOD_TENSORS = [
    ("a.weight", spec("0", "FloatStorage", 6, 0, (2, 3), (3, 1))),
    ("a.bias", spec("1", "FloatStorage", 2, 0, (2,), (1,))),
    ("n", spec("2", "LongStorage", 1, 0, (1,), (1,))),
    ("b.view", spec("0", "FloatStorage", 6, 3, (3,), (1,))),  # shares a.weight's storage
]
GOOD_STORAGES = {"0": f32(0, 1, 2, 3, 4, 5), "1": f32(0.5, -1.5), "2": struct.pack("<q", 7)}
GOOD_EXPECTED = {
    "a.weight": {"dtype": "float32", "shape": [2, 3], "values": [0, 1, 2, 3, 4, 5]},
    "a.bias": {"dtype": "float32", "shape": [2], "values": [0.5, -1.5]},
    "n": {"dtype": "int64", "shape": [1], "values": [7]},
    "b.view": {"dtype": "float32", "shape": [3], "values": [3, 4, 5]},
}
META = ["", "a", "b"]


def write_all(out):
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    pwned = out / "pwned"
    a_weight = GOOD_TENSORS[:1]

    checkpoint(out / "good-archive.pth", "archive", GOOD_TENSORS, GOOD_STORAGES, metadata=META)
    checkpoint(out / "good-legacy.pth", "good-legacy", GOOD_TENSORS, GOOD_STORAGES, newer=False, metadata=META)
    checkpoint(out / "transposed.pth", "archive", [("t", spec("0", "FloatStorage", 6, 0, (3, 2), (1, 3)))],
               {"0": f32(0, 1, 2, 3, 4, 5)})
    checkpoint(out / "hostile-os-system.pth", "archive", a_weight, {"0": GOOD_STORAGES["0"]},
               extra=evil_call("os", "system", f"echo pwned > {shlex.quote(str(pwned))}"))
    checkpoint(out / "hostile-eval.pth", "archive", a_weight, {"0": GOOD_STORAGES["0"]},
               extra=evil_call("builtins", "eval", f"__import__('os').system('echo pwned > {pwned}')"))
    good = (out / "good-archive.pth").read_bytes()
    (out / "truncated.pth").write_bytes(good[: len(good) // 2])
    checkpoint(out / "short-storage.pth", "archive", [("w", spec("0", "FloatStorage", 8, 0, (4, 4), (4, 1)))],
               {"0": f32(*range(8))})
    checkpoint(out / "absurd-shape.pth", "archive", [("w", spec("0", "FloatStorage", 4, 0, (10**12, 2), (2, 1)))],
               {"0": f32(1, 2, 3, 4)})
    # Beyond the basic set: >256 memo entries (LONG_BINPUT / LONG_BINGET, as in real
    # checkpoints), string-sorted storage keys 0,1,10,100,... and a 0-d int64 tensor,
    # which is how real files store num_batches_tracked (size and stride both ()).
    many = [(f"m{i}.w", spec(str(i), "FloatStorage", 1, 0, (1,), (1,))) for i in range(100)]
    many.append(("bn.num_batches_tracked", spec("100", "LongStorage", 1, 0, (), ())))
    storages = {str(i): f32(i) for i in range(100)} | {"100": struct.pack("<q", 3)}
    checkpoint(out / "many.pth", "archive", many, storages, metadata=[""] + [f"m{i}" for i in range(100)] + ["bn"])
    noise = bytes(random.Random(1234).randrange(256) for _ in range(100))
    (out / "not-a-zip.pth").write_bytes(b"\x00" + noise[1:])  # never starts with "PK"

    expected = {
        "good-archive.pth": GOOD_EXPECTED,
        "good-legacy.pth": GOOD_EXPECTED,
        "transposed.pth": {"t": {"dtype": "float32", "shape": [3, 2], "values": [0, 3, 1, 4, 2, 5]}},
        "many.pth": {f"m{i}.w": {"dtype": "float32", "shape": [1], "values": [i]} for i in range(100)}
        | {"bn.num_batches_tracked": {"dtype": "int64", "shape": [], "values": [3]}},
        "must_fail": {
            "hostile-os-system.pth": "global os.system",
            "hostile-eval.pth": "global builtins.eval",
            "truncated.pth": "zip cut in half (no central directory)",
            "short-storage.pth": "shape [4,4] needs 16 floats, storage has 8",
            "absurd-shape.pth": "shape [1e12,2] over a 4-float storage",
            "not-a-zip.pth": "not a zip",
        },
        "pwned_marker": str(pwned),  # must never exist after loading the hostile files
    }
    (out / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")
    return out, expected


# ---------------------------------------------------------------- safe reader (for verification)

Tensor = collections.namedtuple("Tensor", "storage offset shape stride requires_grad hooks")
DTYPES = {"FloatStorage": ("float32", "f", 4), "LongStorage": ("int64", "q", 8), "DoubleStorage": ("float64", "d", 8),
          "HalfStorage": ("float16", "e", 2), "IntStorage": ("int32", "i", 4), "ByteStorage": ("uint8", "B", 1)}


class ForbiddenGlobal(pickle.UnpicklingError):
    pass


class SafeUnpickler(pickle.Unpickler):
    """Resolves only the globals a state dict needs, to inert stand-ins."""

    def __init__(self, data):
        super().__init__(io.BytesIO(data))
        self.persistent_ids = []

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict  # plain data container, calls nothing
        if (module, name) in (("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter")):
            return lambda *a: a[0] if name == "_rebuild_parameter" else Tensor(*a[:6])
        if module == "torch" and name in DTYPES:
            return ("storage-type", name)
        raise ForbiddenGlobal(f"forbidden global {module}.{name}")

    def persistent_load(self, pid):
        self.persistent_ids.append(pid)
        return pid  # ('storage', ('storage-type', X), key, location, numel)


def load(path):
    """Returns {name: (dtype, shape, flat row-major values)}; raises on anything unsafe/invalid."""
    with zipfile.ZipFile(path) as z:
        pkl = [n for n in z.namelist() if n.endswith("/data.pkl")]
        assert len(pkl) == 1, pkl
        prefix = pkl[0][: -len("data.pkl")]
        sd = SafeUnpickler(z.read(pkl[0])).load()
        out = {}
        for name, t in sd.items():
            _, (_, stype), key, _, numel = t.storage
            dtype, fmt, size = DTYPES[stype]
            raw = z.read(prefix + "data/" + key)
            if len(raw) != numel * size:
                raise ValueError(f"{name}: storage {key} has {len(raw)} bytes, numel says {numel}")
            count = 1
            for d in t.shape:
                count *= d
            last = t.offset + sum((d - 1) * s for d, s in zip(t.shape, t.stride)) if count else -1
            if last >= numel or t.offset < 0:
                raise ValueError(f"{name}: shape {t.shape} stride {t.stride} offset {t.offset} exceeds numel {numel}")
            vals = struct.unpack(f"<{numel}{fmt}", raw)
            idx = [t.offset]
            for d, s in zip(t.shape, t.stride):  # row-major walk over the strided view
                idx = [i + k * s for i in idx for k in range(d)]
            out[name] = (dtype, list(t.shape), [vals[i] for i in idx])
        return out, sd


def inspect(path):
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        print("entries:", len(names), "non-storage:", [n for n in names if "/data/" not in n])
        pkl = [n for n in names if n.endswith("/data.pkl")][0]
        data = z.read(pkl)
    ops, globs = collections.Counter(), collections.Counter()
    for op, arg, _ in pickletools.genops(data):
        ops[op.name] += 1
        if op.name in ("GLOBAL", "STACK_GLOBAL"):
            globs[arg] += 1
    print("prefix:", pkl[: -len("/data.pkl")])
    print("opcodes:", dict(ops.most_common()))
    print("globals:", dict(globs))
    try:
        up = SafeUnpickler(data)
        up.load()
        print("persistent ids:", len(up.persistent_ids), "storage types:",
              sorted({pid[1][1] for pid in up.persistent_ids}))
    except ForbiddenGlobal as e:
        print("REJECTED:", e)


def verify(out, expected):
    for fname in ("good-archive.pth", "good-legacy.pth", "transposed.pth", "many.pth"):
        tensors, sd = load(out / fname)
        got = {k: {"dtype": d, "shape": s, "values": v} for k, (d, s, v) in tensors.items()}
        assert got == expected[fname], (fname, got)
        pickletools.dis(zipfile.ZipFile(out / fname).read(zipfile.ZipFile(out / fname).namelist()[0]), io.StringIO())
        meta = f", _metadata {len(sd._metadata)} modules" if hasattr(sd, "_metadata") else ""
        print(f"ok   {fname}: {len(got)} tensors {sorted(got)[:4]}{meta}")
    for fname, why in expected["must_fail"].items():
        try:
            load(out / fname)
        except (ForbiddenGlobal, ValueError, zipfile.BadZipFile) as e:
            assert fname.startswith("hostile") == isinstance(e, ForbiddenGlobal), (fname, e)
            assert why.split()[-1] in str(e) or not fname.startswith("hostile"), (fname, e)
            print(f"ok   {fname} rejected: {type(e).__name__}: {e}")
        else:
            raise AssertionError(f"{fname} loaded but should fail ({why})")
    assert not Path(expected["pwned_marker"]).exists(), "hostile payload ran!"


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--inspect":
        inspect(sys.argv[2])
    elif len(sys.argv) == 2:
        verify(*write_all(sys.argv[1]))
    else:
        sys.exit(__doc__)
