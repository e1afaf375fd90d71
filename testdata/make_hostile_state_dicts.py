"""Writes testdata/hostile-state-dicts/: small PyTorch state_dicts that `srpo-model import` must
refuse, each with the field its error has to name, plus two good controls.

Python's standard library only (no torch): the `.pth` files are written the way `torch.save`
writes them (a zip of `<name>/data.pkl`, pickle protocol 2 with persistent storage ids, and one
raw little-endian storage per tensor), the `.safetensors` files byte by byte.

    python3 testdata/make_hostile_state_dicts.py

`manifest.json` maps each file to the text its error message must contain (`null` for the
controls, which must import).
"""

import io
import json
import math
import pickle
import struct
import sys
import types
import zipfile
from collections import OrderedDict
from pathlib import Path

OUT = Path(__file__).resolve().parent / "hostile-state-dicts"

# a Dirac policy 3 -> 4 -> 4 -> 2, upstream's key names
SHAPES = OrderedDict(
    [
        ("SRPO_policy.net.0.weight", [4, 3]),
        ("SRPO_policy.net.0.bias", [4]),
        ("SRPO_policy.net.2.weight", [4, 4]),
        ("SRPO_policy.net.2.bias", [4]),
        ("SRPO_policy.net.4.weight", [2, 4]),
        ("SRPO_policy.net.4.bias", [2]),
    ]
)


def numel(shape):
    n = 1
    for d in shape:
        n *= d
    return n


def good_tensors():
    out = OrderedDict()
    for i, (name, shape) in enumerate(SHAPES.items()):
        out[name] = (shape, [((i * 7 + j * 3) % 11 - 5) / 10 for j in range(numel(shape))])
    return out


# --- safetensors -------------------------------------------------------------------------


def safetensors_bytes(tensors, header_edit=None, dtype="F32"):
    header, data, offset = OrderedDict(), b"", 0
    for name, (shape, values) in tensors.items():
        raw = struct.pack(f"<{len(values)}{'d' if dtype == 'F64' else 'f'}", *values)
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len(raw)]}
        data += raw
        offset += len(raw)
    text = json.dumps(header, separators=(",", ":"))
    if header_edit:
        text = header_edit(text)
    text += " " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text.encode() + data


def duplicate_first_entry(text):
    """The first tensor's entry written twice, same offsets: safetensors keeps one."""
    body = json.loads(text, object_pairs_hook=OrderedDict)
    name, entry = next(iter(body.items()))
    first = json.dumps({name: entry}, separators=(",", ":"))[1:-1]
    return "{" + first + "," + text[1:]


# --- .pth (torch.save's zip layout) ------------------------------------------------------


def fake_torch():
    """Module objects named like torch's, so pickle writes the globals torch.load expects."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    class FloatStorage:
        pass

    FloatStorage.__module__ = "torch"
    FloatStorage.__qualname__ = "FloatStorage"
    torch.FloatStorage = FloatStorage

    def _rebuild_tensor_v2(*args):
        raise RuntimeError("only for pickling")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch._utils = utils
    sys.modules["torch"] = torch
    sys.modules["torch._utils"] = utils
    return torch


TORCH = fake_torch()


class Storage:
    def __init__(self, key, n):
        self.key, self.n = key, n


class Tensor:
    def __init__(self, storage, shape):
        self.storage, self.shape = storage, shape

    def __reduce_ex__(self, protocol):
        stride, s = [], 1
        for d in reversed(self.shape):
            stride.insert(0, s)
            s *= d
        return (
            TORCH._utils._rebuild_tensor_v2,
            (self.storage, 0, tuple(self.shape), tuple(stride), False, OrderedDict()),
        )


class Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", TORCH.FloatStorage, obj.key, "cpu", obj.n)
        return None


def pth_bytes(tensors, rename=None, drop_storage=None, pickle_edit=None, truncate=None):
    entries, state = OrderedDict(), OrderedDict()
    for i, (name, (shape, values)) in enumerate(tensors.items()):
        key = str(i)
        entries[key] = struct.pack(f"<{len(values)}f", *values)
        state[name] = Tensor(Storage(key, len(values)), shape)
    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump(state)
    pkl = buf.getvalue()
    if rename:
        old, new = rename
        assert len(old) == len(new)
        pkl = pkl.replace(old.encode(), new.encode(), 1)
    if pickle_edit:
        pkl = pickle_edit(pkl)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        z.writestr("policy/data.pkl", pkl)
        z.writestr("policy/byteorder", "little")
        for key, raw in entries.items():
            if key != drop_storage:
                z.writestr(f"policy/data/{key}", raw)
        z.writestr("policy/version", "3\n")
    b = out.getvalue()
    return b[:truncate] if truncate else b


def with_value(name, value):
    t = good_tensors()
    shape, values = t[name]
    values = list(values)
    values[1] = value
    t[name] = (shape, values)
    return t


def main():
    OUT.mkdir(exist_ok=True)
    for old in OUT.iterdir():
        old.unlink()
    good = good_tensors()
    transposed = good_tensors()
    transposed["SRPO_policy.net.0.weight"] = ([3, 4], transposed["SRPO_policy.net.0.weight"][1])
    missing = good_tensors()
    del missing["SRPO_policy.net.2.bias"]
    extra = good_tensors()
    extra["optimizer.step"] = ([1], [1.0])
    cases = {
        # controls: these must import
        "ok.safetensors": (safetensors_bytes(good), None),
        "ok.pth": (pth_bytes(good), None),
        # the same tensor named twice
        "duplicate-key.safetensors": (
            safetensors_bytes(good, duplicate_first_entry),
            "SRPO_policy.net.0.weight",
        ),
        "duplicate-key.pth": (
            pth_bytes(good, rename=("SRPO_policy.net.2.bias", "SRPO_policy.net.0.bias")),
            "SRPO_policy.net.0.bias",
        ),
        # weights no forward pass survives
        "nan-weight.safetensors": (
            safetensors_bytes(with_value("SRPO_policy.net.2.weight", math.nan)),
            "net.2.weight",
        ),
        "inf-bias.safetensors": (
            safetensors_bytes(with_value("SRPO_policy.net.4.bias", math.inf)),
            "net.4.bias",
        ),
        "nan-weight.pth": (
            pth_bytes(with_value("SRPO_policy.net.0.weight", math.nan)),
            "net.0.weight",
        ),
        "minus-inf-bias.pth": (
            pth_bytes(with_value("SRPO_policy.net.2.bias", -math.inf)),
            "net.2.bias",
        ),
        # shapes and names that do not make a policy
        "transposed-first-layer.safetensors": (safetensors_bytes(transposed), "net.0"),
        "missing-bias.pth": (pth_bytes(missing), "net.2.bias"),
        "unknown-tensor.safetensors": (safetensors_bytes(extra), "optimizer.step"),
        "f64-dtype.safetensors": (safetensors_bytes(good, dtype="F64"), "dtype"),
        # broken containers
        "truncated.safetensors": (safetensors_bytes(good)[:-9], "safetensors"),
        "truncated.pth": (pth_bytes(good, truncate=700), "zip"),
        "missing-storage.pth": (pth_bytes(good, drop_storage="3"), "policy/data/3"),
        "code-execution.pth": (
            pth_bytes(
                good,
                pickle_edit=lambda p: p.replace(b"collections\nOrderedDict\n", b"os\nsystem\n", 1),
            ),
            "os.system",
        ),
    }
    manifest = {}
    for name, (data, field) in cases.items():
        (OUT / name).write_bytes(data)
        manifest[name] = field
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    print(f"wrote {len(cases)} files to {OUT}")


if __name__ == "__main__":
    main()
