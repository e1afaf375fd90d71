"""The policy (and the IQL critic) of an srpo model file, computed in numpy: an in-process
reference to check the server's answers against (and to evaluate a file without a server). Reads the safetensors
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


def _linear_layers(tensors, prefix, path):
    """(weight, bias) in float64 of the `PREFIX.{0,2,4,…}` Linear layers (upstream's
    nn.Sequential numbering, activations in between)."""
    layers = []
    i = 0
    while f"{prefix}.{i}.weight" in tensors:
        w, b = tensors[f"{prefix}.{i}.weight"], tensors[f"{prefix}.{i}.bias"]
        layers.append((w.astype(np.float64), b.astype(np.float64)))
        i += 2
    if not layers:
        raise ValueError(f"{path}: no tensors {prefix}.0.weight …")
    return layers


class ReferencePolicy:
    """tanh(MLP(normalised obs)) of a model file, in float64 (`net.{0,2,…}` layers)."""

    def __init__(self, path):
        tensors, meta = read_safetensors(path)
        self.layers = _linear_layers(tensors, "net", path)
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


class ReferenceCritic:
    """The IQL critic of a model file (`critic.*`) or of a trainer critic stage file, in float64:
    the target twin-Q heads, which take `[action, state]` as upstream's TwinQ does, and V, both
    ReLU MLPs with a scalar output. Values are in the trainer's reward units: divide by
    `reward_factor` (the file's `srpo.reward_factor`, NaN when absent) for the dataset's."""

    def __init__(self, path):
        tensors, meta = read_safetensors(path)
        prefix = "critic." if "critic.vf.v.0.weight" in tensors else ""
        self.heads = [_linear_layers(tensors, f"{prefix}q0_target.q{i}", path) for i in (1, 2)]
        self.value = _linear_layers(tensors, f"{prefix}vf.v", path)
        self.reward_factor = float(meta.get("srpo.reward_factor", "nan"))

    def v(self, s) -> np.ndarray:
        """V(s) for states `[..., obs_dim]`."""
        return _relu_mlp(self.value, np.asarray(s, dtype=np.float64))[0]

    def q(self, s, a) -> tuple:
        """(Q of each target head `[2, ...]`, dQ/da of each head `[2, ..., act_dim]`) for states
        `[..., obs_dim]` and actions `[..., act_dim]`."""
        a = np.asarray(a, dtype=np.float64)
        x = np.concatenate([a, np.asarray(s, dtype=np.float64)], axis=-1)
        out = [_relu_mlp(layers, x) for layers in self.heads]
        return np.stack([q for q, _ in out]), np.stack([g[..., : a.shape[-1]] for _, g in out])


def _relu_mlp(layers, x):
    """(output, d output / d x) of a ReLU MLP with one output."""
    shape, masks = x.shape, []
    for k, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if k + 1 < len(layers):
            masks.append(x > 0)
            x = np.maximum(x, 0.0)
    d = layers[-1][0][0]
    for (w, _), m in zip(reversed(layers[:-1]), reversed(masks)):
        d = (d * m) @ w
    return x[..., 0], np.broadcast_to(d, shape)
