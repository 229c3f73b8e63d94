#!/usr/bin/env python3
"""Writes checkpoints in PyTorch's `torch.save` zip format without PyTorch: a protocol-2 pickle
of an OrderedDict state dict (with the `_metadata` attribute torch attaches), tensors as
`torch._utils._rebuild_tensor_v2` calls over persistent-id storages, raw little-endian storages,
`version` and `byteorder` entries, all under a folder named after the file, as torch.save does.

Used by the `drsc convert` tests:

    python3 tools/make_test_pth.py tiny OUTDIR
        tiny_flat.pth (flat state dict) and tiny_wrapped.pth ({'params': …} with 'module.' keys)
    python3 tools/make_test_pth.py from-raw MANIFEST.json RAW.bin OUT.pth [--wrap KEY] [--prefix P]
        MANIFEST: [{"name": …, "shape": […], "offset": element offset into RAW.bin (f32 LE)}]
"""
import collections
import io
import json
import os
import pickle
import struct
import sys
import types
import zipfile


def _module(name):
    mod = sys.modules.get(name)
    if mod is None:
        mod = types.ModuleType(name)
        sys.modules[name] = mod
    return mod


def _rebuild_tensor_v2(*args):  # stand-in, pickled by reference only
    raise RuntimeError("placeholder")


class FloatStorage:  # stand-in for torch.FloatStorage, pickled by reference only
    pass


_rebuild_tensor_v2.__module__ = "torch._utils"
_rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
FloatStorage.__module__ = "torch"
FloatStorage.__qualname__ = "FloatStorage"
_module("torch").FloatStorage = FloatStorage
_module("torch._utils")._rebuild_tensor_v2 = _rebuild_tensor_v2


class _Storage:
    def __init__(self, key, data):
        self.key, self.data = key, data  # data: bytes (f32 little-endian)


class _Tensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, tuple(shape)

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc)
            acc *= d
        hooks = collections.OrderedDict()
        return (_rebuild_tensor_v2, (self.storage, 0, self.shape, tuple(stride), False, hooks))


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, _Storage):
            return ("storage", FloatStorage, obj.key, "cpu", len(obj.data) // 4)
        return None


def save(path, entries, wrap=None, prefix=""):
    """entries: list of (name, shape, f32 little-endian bytes)."""
    storages, sd = [], collections.OrderedDict()
    for i, (name, shape, data) in enumerate(entries):
        s = _Storage(str(i), data)
        storages.append(s)
        sd[prefix + name] = _Tensor(s, shape)
    sd._metadata = collections.OrderedDict({"": {"version": 1}})
    obj = {wrap: sd, "iter": 7} if wrap else sd
    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(obj)
    stem = os.path.splitext(os.path.basename(path))[0]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{stem}/data.pkl", buf.getvalue())
        z.writestr(f"{stem}/byteorder", "little")
        for s in storages:
            z.writestr(f"{stem}/data/{s.key}", s.data)
        z.writestr(f"{stem}/version", "3\n")
        z.writestr(f"{stem}/.data/serialization_id", "0123456789")


def _f32(values):
    return struct.pack(f"<{len(values)}f", *values)


def main(argv):
    if len(argv) >= 2 and argv[0] == "tiny":
        out = argv[1]
        entries = [
            ("a.weight", (2, 3), _f32([0.5 * i - 1.0 for i in range(6)])),
            ("a.bias", (3,), _f32([0.25, -0.5, 2.0])),
        ]
        save(os.path.join(out, "tiny_flat.pth"), entries)
        save(os.path.join(out, "tiny_wrapped.pth"), entries, wrap="params", prefix="module.")
        return 0
    if len(argv) >= 4 and argv[0] == "from-raw":
        manifest = json.load(open(argv[1]))
        raw = open(argv[2], "rb").read()
        wrap = argv[argv.index("--wrap") + 1] if "--wrap" in argv else None
        prefix = argv[argv.index("--prefix") + 1] if "--prefix" in argv else ""
        entries = []
        for m in manifest:
            n = 1
            for d in m["shape"]:
                n *= d
            entries.append((m["name"], m["shape"], raw[4 * m["offset"]: 4 * (m["offset"] + n)]))
        save(argv[3], entries, wrap=wrap, prefix=prefix)
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
