"""Typed errors, mirroring the Rust client's `ClientError`."""


class ClientError(Exception):
    """Base of every error the client raises."""


class Timeout(ClientError):
    """No answer within the timeout (the server is alive but busy or stuck)."""


class ServerGone(ClientError):
    """No server on the service (not started yet, or it died); the next call reconnects."""


class DimMismatch(ClientError):
    """An observation or action of the wrong width."""

    def __init__(self, what: str, expected: int, found: int):
        super().__init__(f"dimension mismatch: {what} is {found}, expected {expected}")
        self.what, self.expected, self.found = what, expected, found


class Rejected(ClientError):
    """The server refused the request; `status` is the code, `status_name` its name."""

    def __init__(self, status: int, status_name: str):
        super().__init__(f"request rejected by the server: {status_name}")
        self.status, self.status_name = status, status_name


class NonFinite(Rejected):
    """The observation holds NaN or infinity."""


class WrongObsLen(Rejected):
    """The observation's length is not the model's."""


class ProtocolMismatch(ClientError):
    """The server speaks another protocol version."""


class IpcError(ClientError):
    """iceoryx2 failed (shared memory, ports, events)."""
