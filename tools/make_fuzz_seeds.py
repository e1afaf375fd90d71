#!/usr/bin/env python3
"""Writes the fuzz seed corpora: tiny valid model files and a tiny torch.save-style archive.

Standard library only (no torch, no numpy), so it runs anywhere:
    python3 tools/make_fuzz_seeds.py
"""
import json
import os
import random
import struct
import zipfile

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fuzz", "corpus")


def safetensors(tensors, metadata):
    header, data = {}, b""
    for name in sorted(tensors):
        shape, values = tensors[name]
        raw = struct.pack("<%df" % len(values), *values)
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    header["__metadata__"] = metadata
    text = json.dumps(header, separators=(",", ":"))
    text += " " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text.encode() + data


def policy(dims, rng):
    t = {}
    for i, (fan_in, out) in enumerate(zip(dims, dims[1:])):
        t["net.%d.weight" % (2 * i)] = ([out, fan_in], [rng.uniform(-1, 1) for _ in range(out * fan_in)])
        t["net.%d.bias" % (2 * i)] = ([out], [rng.uniform(-1, 1) for _ in range(out)])
    return t


def meta(dims, version):
    return {
        "format": "srpo-policy", "format_version": "1", "model_version": str(version),
        "arch": "dirac-mlp", "obs_dim": str(dims[0]), "act_dim": str(dims[-1]),
        "hidden": ",".join(map(str, dims[1:-1])), "activation": "relu", "output_activation": "tanh",
    }


def pickle_state_dict(names_shapes):
    """Protocol-2 pickle of an OrderedDict of FloatStorage tensors, as torch.save writes it."""
    out = bytearray(b"\x80\x02}q\x00(")
    for key, (name, shape) in enumerate(names_shapes):
        n = len(name.encode())
        out += b"X" + struct.pack("<I", n) + name.encode()
        out += b"ctorch._utils\n_rebuild_tensor_v2\n("
        out += b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\n"
        k = str(key).encode()
        out += b"X" + struct.pack("<I", len(k)) + k + b"X\x03\x00\x00\x00cpu"
        numel = 1
        for d in shape:
            numel *= d
        out += b"J" + struct.pack("<i", numel) + b"tQ"
        out += b"K\x00" + b"(" + b"".join(b"J" + struct.pack("<i", d) for d in shape) + b"t"
        strides, acc = [], 1
        for d in reversed(shape):
            strides.insert(0, acc)
            acc *= d
        out += b"(" + b"".join(b"J" + struct.pack("<i", s) for s in strides) + b"t"
        out += b"\x89ccollections\nOrderedDict\n)Rt" + b"R"
    out += b"u."
    return bytes(out)


def main():
    rng = random.Random(0)
    os.makedirs(os.path.join(ROOT, "parse_model"), exist_ok=True)
    os.makedirs(os.path.join(ROOT, "import_pth"), exist_ok=True)
    for i, dims in enumerate([[3, 4, 2], [2, 1], [5, 8, 8, 3]]):
        path = os.path.join(ROOT, "parse_model", "tiny_%d.safetensors" % i)
        with open(path, "wb") as f:
            f.write(safetensors(policy(dims, rng), meta(dims, i + 1)))
    t = policy([3, 4, 2], rng)
    names = sorted(t)
    path = os.path.join(ROOT, "import_pth", "tiny.pth")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("tiny/data.pkl", pickle_state_dict([(n, t[n][0]) for n in names]))
        z.writestr("tiny/byteorder", "little")
        for key, n in enumerate(names):
            z.writestr("tiny/data/%d" % key, struct.pack("<%df" % len(t[n][1]), *t[n][1]))
        z.writestr("tiny/version", "3\n")


if __name__ == "__main__":
    main()
