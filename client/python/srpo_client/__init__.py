"""Python controllers for srpo-server: `PolicyClient(service).act(obs) -> (action,
model_version)` over iceoryx2 shared memory, typed errors, and `srpo-eval` (gymnasium
episodes with every action from the server)."""

from .client import PolicyClient, iceoryx_config
from .errors import (
    ClientError,
    DimMismatch,
    IpcError,
    NonFinite,
    ProtocolMismatch,
    Rejected,
    ServerGone,
    Timeout,
    WrongObsLen,
)

__all__ = [
    "PolicyClient",
    "iceoryx_config",
    "ClientError",
    "DimMismatch",
    "IpcError",
    "NonFinite",
    "ProtocolMismatch",
    "Rejected",
    "ServerGone",
    "Timeout",
    "WrongObsLen",
]
