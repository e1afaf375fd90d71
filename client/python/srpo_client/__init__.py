"""Python controllers for srpo-server: `PolicyClient(service).act(obs) -> (action,
model_version)` over iceoryx2 shared memory, the streaming helpers
(`ObservationPublisher`, `ActionSubscriber`), typed errors, and `srpo-eval` (gymnasium
episodes with every action from the server)."""

from .client import PolicyClient, iceoryx_config
from .stream import ActionSubscriber, ObservationPublisher, StreamAction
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
    "ObservationPublisher",
    "ActionSubscriber",
    "StreamAction",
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
