"""ctypes mirrors of the Rust wire types (`wire/src/lib.rs`): the same sizes, alignments,
field offsets and iceoryx2 type names. `tests/test_wire.py` compares them with what
`srpo-client wire-layout` reports, and iceoryx2 itself refuses to open a service whose type
names, sizes or alignments differ."""

import ctypes

#: Request/response protocol version (`srpo_wire::PROTOCOL_VERSION`).
PROTOCOL_VERSION = 1
#: Largest action a response carries.
MAX_ACT = 64
#: Largest observation a request may carry.
MAX_OBS = 65_536
#: The iceoryx2 node name of a server (`srpo_wire::SERVER_NODE_NAME`).
SERVER_NODE_NAME = "srpo-server"

#: Service attribute keys.
ATTR_OBS_DIM = "srpo.obs_dim"
ATTR_ACT_DIM = "srpo.act_dim"
ATTR_PROTOCOL = "srpo.protocol"


class Status:
    """Status codes of a response (`srpo_wire::Status`)."""

    OK = 0
    BAD_PROTOCOL = 1
    WRONG_OBS_LEN = 2
    NON_FINITE = 3
    DEADLINE_EXPIRED = 4
    INTERNAL = 5

    NAMES = {
        0: "ok",
        1: "bad_protocol",
        2: "wrong_obs_len",
        3: "non_finite",
        4: "deadline_expired",
        5: "internal",
    }

    @classmethod
    def name(cls, code: int) -> str:
        return cls.NAMES.get(code, "unknown")


class RequestHeader(ctypes.Structure):
    """Request user header; the observation follows as the `[f32]` payload."""

    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("deadline_unix_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "srpo.RequestHeader.v1"


class PolicyResponse(ctypes.Structure):
    """The server's answer to one request."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("model_version", ctypes.c_uint64),
        ("compute_ns", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("act_len", ctypes.c_uint32),
        ("action", ctypes.c_float * MAX_ACT),
    ]

    @staticmethod
    def type_name() -> str:
        return "srpo.PolicyResponse.v1"


#: Most observations one observation sample (or batched request) carries.
MAX_BATCH = 64
#: `ActionHeader.flags`: a replay of the source's last action for a late subscriber.
ACTION_REPLAY = 1


class ObservationHeader(ctypes.Structure):
    """User header of an observation sample (`srpo_wire::ObservationHeader`); `count ×
    obs_dim` floats follow."""

    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("count", ctypes.c_uint32),
        ("source_id", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("timestamp_unix_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "srpo.ObservationHeader.v1"


class ActionHeader(ctypes.Structure):
    """User header of an action sample (`srpo_wire::ActionHeader`); `count × act_dim`
    floats follow."""

    _fields_ = [
        ("source_id", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("timestamp_unix_ns", ctypes.c_uint64),
        ("model_version", ctypes.c_uint64),
        ("server_ns", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("count", ctypes.c_uint32),
        ("act_dim", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "srpo.ActionHeader.v1"


def stream_names(obs_topic: str, action_topic: str) -> dict:
    """The services of a stream (`srpo_wire::StreamNames`)."""
    return {
        "obs": obs_topic,
        "actions": action_topic,
        "obs_wake": f"{obs_topic}/wake",
        "actions_wake": f"{action_topic}/wake",
    }


def service_names(base: str) -> dict:
    """The services of one policy endpoint (`srpo_wire::ServiceNames`)."""
    return {
        "policy": base,
        "wake_server": f"{base}/wake-server",
        "wake_clients": f"{base}/wake-clients",
    }
