"""`PolicyClient`: actions from srpo-server over iceoryx2 shared memory."""

import ctypes
import time
from typing import Optional, Tuple

import iceoryx2 as iox2
import numpy as np

from . import errors
from .wire import (
    ATTR_ACT_DIM,
    ATTR_OBS_DIM,
    ATTR_PROTOCOL,
    MAX_ACT,
    PROTOCOL_VERSION,
    SERVER_NODE_NAME,
    PolicyResponse,
    RequestHeader,
    Status,
    service_names,
)

_REJECTED = {Status.NON_FINITE: errors.NonFinite, Status.WRONG_OBS_LEN: errors.WrongObsLen}


def _ipc(what: str, e: Exception) -> errors.ClientError:
    return errors.IpcError(f"{what}: {e!r}")


def iceoryx_config(domain: Optional[str] = None, iox_root: Optional[str] = None):
    """The iceoryx2 configuration of a domain, as `srpo_wire::iceoryx_config` builds it:
    processes of different domains never see each other (`srpo_<domain>_` file prefix);
    `iox_root` relocates iceoryx2's files; dead nodes are the server's to clean, not a
    client's on start-up or exit (a client killed while cleaning can cost a dead client its
    slot for good: docs/RELIABILITY.md)."""
    config = iox2.config.default()
    config.global_cfg.node.cleanup_dead_nodes_on_creation = False
    config.global_cfg.node.cleanup_dead_nodes_on_destruction = False
    config.global_cfg.service.cleanup_dead_nodes_on_open = False
    if domain is not None:
        config.global_cfg.prefix = iox2.FileName.new(f"srpo_{domain}_")
    if iox_root is not None:
        root = str(iox_root)
        config.global_cfg.root_path = iox2.Path.new(root if root.endswith("/") else root + "/")
    return config


def _remove_dead_servers(config):
    """Cleans up dead server nodes (by name, `wire.SERVER_NODE_NAME`) and no other: a dead
    server has no living server to clean it; a dead client is the server's to clean."""
    try:
        states = iox2.Node.list(iox2.ServiceType.Ipc, config)
    except iox2.NodeListFailure:
        return
    for state in states:
        if not isinstance(state, iox2.NodeState.Dead):
            continue
        view = state[0]
        details = view.details
        if details is not None and details.name.as_str() == SERVER_NODE_NAME:
            try:
                view.try_remove_stale_resources()
            except iox2.NodeCleanupFailure:
                pass  # another process is cleaning it, or the next check tries again


def _delete_ports(ports):
    """Deletes iceoryx2 ports given in creation order, newest first: ports go before their
    services and the node (iceoryx2 #1971). One already gone or None is skipped."""
    for p in reversed(ports):
        if p is None:
            continue
        try:
            p.delete()
        except Exception:  # noqa: BLE001 - already gone
            pass


class _Closing:
    """A context manager whose exit calls `close()`."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class PolicyClient(_Closing):
    """A connection to one srpo-server service.

    `act(obs)` returns `(action, model_version)`. `wait="spin"` busy-polls for the answer
    (lowest latency, one core busy while waiting); `wait="block"` sleeps on iceoryx2 events
    after polling `block_spin` seconds. Use it as a context manager (or call `close()`) so the
    shared-memory ports are released in the right order.
    """

    def __init__(
        self,
        service: str,
        *,
        wait: str = "block",
        timeout: float = 1.0,
        connect_timeout: float = 5.0,
        block_spin: float = 20e-6,
        domain: Optional[str] = None,
        iox_root: Optional[str] = None,
        expect_dims: Optional[Tuple[int, int]] = None,
    ):
        if wait not in ("spin", "block"):
            raise ValueError(f"wait must be 'spin' or 'block', not {wait!r}")
        self.service = service
        self.wait = wait
        self.timeout = timeout
        self.block_spin = block_spin
        self._names = service_names(service)
        self._seq = 0
        self._last_request = 0.0
        #: The server's own time for the last answer, in nanoseconds (its `compute_ns`): what
        #: the policy cost, without the transport and Python.
        self.last_compute_ns = 0
        self._ports = []
        self._svc = self._client = self._notifier = self._listener = None
        try:
            self._node = (
                iox2.NodeBuilder.new()
                .config(iceoryx_config(domain, iox_root))
                .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
                .create(iox2.ServiceType.Ipc)
            )
        except Exception as e:  # noqa: BLE001 - iceoryx2 raises its own types
            raise _ipc("creating the node", e) from e
        deadline = time.monotonic() + connect_timeout
        while True:
            try:
                self._open(expect_dims)
                return
            except errors.ServerGone:
                if time.monotonic() >= deadline:
                    self.close()
                    raise
                time.sleep(0.01)
            except Exception:
                self.close()
                raise

    def _open(self, expect_dims):
        try:
            svc = (
                self._node.service_builder(iox2.ServiceName.new(self._names["policy"]))
                .request_response(iox2.Slice[ctypes.c_float], PolicyResponse)
                .request_header(RequestHeader)
                .open()
            )
        except iox2.RequestResponseOpenError as e:
            if "DoesNotExist" in repr(e):
                raise errors.ServerGone(f"no server on service {self.service!r}") from e
            raise _ipc(f"opening {self.service!r}", e) from e
        attrs = {a.key.to_string(): a.value.to_string() for a in svc.attributes.values}
        if attrs.get(ATTR_PROTOCOL) != str(PROTOCOL_VERSION):
            raise errors.ProtocolMismatch(
                f"the server speaks protocol {attrs.get(ATTR_PROTOCOL)!r}, this client {PROTOCOL_VERSION}"
            )
        try:
            obs_dim, act_dim = int(attrs[ATTR_OBS_DIM]), int(attrs[ATTR_ACT_DIM])
        except (KeyError, ValueError) as e:
            raise errors.IpcError(f"service attributes incomplete: {attrs}") from e
        if expect_dims is not None and tuple(expect_dims) != (obs_dim, act_dim):
            raise errors.DimMismatch("the service's (obs_dim, act_dim)", expect_dims, (obs_dim, act_dim))
        if act_dim > MAX_ACT:
            raise errors.DimMismatch("act_dim", MAX_ACT, act_dim)
        if svc.dynamic_config.number_of_servers == 0:
            raise errors.ServerGone(f"no server on service {self.service!r}")

        def event(name):
            try:
                return self._node.service_builder(iox2.ServiceName.new(name)).event().open()
            except iox2.EventOpenError as e:
                if "DoesNotExist" in repr(e):
                    raise errors.ServerGone(f"service {name!r} not there yet") from e
                raise _ipc(f"opening event {name!r}", e) from e

        try:
            client = svc.client_builder().initial_max_slice_len(max(obs_dim, 1)).create()
            wake_server = event(self._names["wake_server"])
            notifier = wake_server.notifier_builder().create()
            listener = None
            if self.wait == "block":
                listener = event(self._names["wake_clients"]).listener_builder().create()
        except errors.ClientError:
            raise
        except Exception as e:  # noqa: BLE001
            raise _ipc("creating the ports", e) from e
        self._svc, self._client, self._notifier, self._listener = svc, client, notifier, listener
        self._ports = [p for p in (client, notifier, listener) if p is not None]
        self.obs_dim, self.act_dim = obs_dim, act_dim

    def act(self, obs, deadline_unix_ns: int = 0) -> Tuple[np.ndarray, int]:
        """The action for `obs` (any array-like of `obs_dim` numbers) and the model version
        that computed it. Raises `DimMismatch`, `Rejected` (`NonFinite`, `WrongObsLen`, …),
        `Timeout`, `ServerGone` or `IpcError`."""
        o = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1)
        if o.shape[0] != self.obs_dim:
            raise errors.DimMismatch("observation length", self.obs_dim, o.shape[0])
        return self._request(o, PROTOCOL_VERSION, deadline_unix_ns)

    def act_unchecked(self, obs, protocol: int = PROTOCOL_VERSION) -> Tuple[np.ndarray, int]:
        """Sends `obs` as given, without the client-side length check: for tests of the
        server's validation."""
        return self._request(np.ascontiguousarray(obs, dtype=np.float32).reshape(-1), protocol, 0)

    def _request(self, o: np.ndarray, protocol: int, deadline_unix_ns: int):
        if self._node is None:
            raise errors.ClientError("the client is closed")
        if self._client is None:
            self._open(None)
        self._seq += 1
        seq = self._seq
        now = time.perf_counter()
        back_to_back = now - self._last_request < 4 * self.block_spin
        self._last_request = now
        try:
            req = self._client.loan_slice_uninit(max(o.shape[0], 1))
            h = req.user_header().contents
            h.protocol, h.flags, h.seq, h.deadline_unix_ns = protocol, 0, seq, deadline_unix_ns
            if o.shape[0]:
                ctypes.memmove(req.payload_ptr, o.ctypes.data, o.nbytes)
            pending = req.assume_init().send()
        except Exception as e:  # noqa: BLE001
            raise _ipc("sending the request", e) from e
        try:
            if pending.number_of_server_connections == 0:
                raise self._server_check()
            self._notifier.notify()
            start = time.perf_counter()
            spin = self.block_spin if back_to_back else 0.0
            while True:
                resp = pending.receive()
                if resp is not None:
                    r = PolicyResponse.from_buffer_copy(resp.payload().contents)
                    resp.delete()
                    break
                elapsed = time.perf_counter() - start
                if elapsed >= self.timeout:
                    raise self._server_check()
                if self._listener is not None and elapsed >= spin:
                    # a wake-up may be for another client's answer: look again after it
                    left = min(self.timeout - elapsed, 0.05)
                    self._listener.timed_wait(iox2.Duration.from_secs_f64(left))
        finally:
            pending.delete()
        if r.seq != seq:
            raise errors.IpcError(f"answer for request {r.seq} arrived for request {seq}")
        if r.status != Status.OK:
            cls = _REJECTED.get(r.status, errors.Rejected)
            raise cls(r.status, Status.name(r.status))
        self.last_compute_ns = int(r.compute_ns)
        return np.frombuffer(r.action, dtype=np.float32, count=r.act_len).copy(), int(r.model_version)

    def _server_check(self) -> errors.ClientError:
        if self._node is not None:
            _remove_dead_servers(self._node.config)
        if self._svc is not None and self._svc.dynamic_config.number_of_servers > 0:
            return errors.Timeout(f"no answer within {self.timeout} s")
        self._release_ports()
        return errors.ServerGone(f"no server on service {self.service!r}")

    def _release_ports(self):
        _delete_ports(self._ports)
        self._ports = []
        self._svc = self._client = self._notifier = self._listener = None

    def close(self):
        """Releases the ports, then the node (idempotent)."""
        self._release_ports()
        # the node has no explicit delete in the Python binding: dropping the last reference
        # after the ports releases it
        self._node = None

    def __del__(self):
        self.close()
