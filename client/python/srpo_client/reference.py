"""The policy of an srpo model file, computed in numpy: an in-process reference to check the
server's answers against (and to evaluate a file without a server). Reads the safetensors
container directly (F32 tensors), so it needs nothing beyond numpy; it does not validate the
file the way the Rust reader does — serve files, do not trust them, on that basis."""

import json
import struct

import numpy as np

_ACTIVATIONS = {
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
    "identity": lambda x: x,
    "mish": lambda x: x * np.tanh(np.logaddexp(0.0, x)),
}


def read_safetensors(path):
    """(tensors as float32 arrays, metadata) of a safetensors file."""
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {}) or {}
    body = data[8 + n :]
    tensors = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            continue
        lo, hi = t["data_offsets"]
        tensors[name] = np.frombuffer(body[lo:hi], dtype="<f4").reshape(t["shape"])
    return tensors, meta


class ReferencePolicy:
    """tanh(MLP(normalised obs)) of a model file, in float64 (`net.{0,2,…}` layers)."""

    def __init__(self, path):
        tensors, meta = read_safetensors(path)
        self.layers = []
        i = 0
        while f"net.{i}.weight" in tensors:
            w, b = tensors[f"net.{i}.weight"], tensors[f"net.{i}.bias"]
            self.layers.append((w.astype(np.float64), b.astype(np.float64)))
            i += 2
        if not self.layers:
            raise ValueError(f"{path}: no policy tensors (net.0.weight …)")
        self.hidden = _ACTIVATIONS[meta.get("activation", "relu")]
        self.output = _ACTIVATIONS[meta.get("output_activation", "tanh")]
        self.norm = None
        if "obs_mean" in tensors:
            self.norm = (tensors["obs_mean"].astype(np.float64), tensors["obs_std"].astype(np.float64))
        self.action_scale = float(meta.get("srpo.action_scale", "1"))
        self.model_version = int(meta.get("model_version", "0"))
        self.obs_dim = self.layers[0][0].shape[1]
        self.act_dim = self.layers[-1][0].shape[0]

    def act(self, obs) -> np.ndarray:
        """The network's output (in [-1, 1] for tanh), as the server answers it."""
        x = np.asarray(obs, dtype=np.float32).astype(np.float64)
        if self.norm is not None:
            x = (x - self.norm[0]) / self.norm[1]
        for k, (w, b) in enumerate(self.layers):
            x = w @ x + b
            x = self.output(x) if k + 1 == len(self.layers) else self.hidden(x)
        return x
