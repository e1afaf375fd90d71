"""Both ends of a streaming server (`srpo-server --mode stream`): `ObservationPublisher`
for a state estimator, `ActionSubscriber` for a motor driver. The Rust helpers in
`client/src/stream.rs` do the same; the wire types are in `wire.py`."""

import ctypes
import time
from dataclasses import dataclass
from typing import Dict, Optional

import iceoryx2 as iox2
import numpy as np

from . import errors
from .client import _Closing, _delete_ports, _ipc, iceoryx_config
from .wire import (
    ACTION_REPLAY,
    ATTR_ACT_DIM,
    ATTR_OBS_DIM,
    ATTR_PROTOCOL,
    MAX_BATCH,
    PROTOCOL_VERSION,
    ActionHeader,
    ObservationHeader,
    Status,
)


def _node(domain, iox_root):
    return (
        iox2.NodeBuilder.new()
        .config(iceoryx_config(domain, iox_root))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def _open_topic(node, topic: str, header, connect_timeout: float):
    deadline = time.monotonic() + connect_timeout
    while True:
        try:
            return (
                node.service_builder(iox2.ServiceName.new(topic))
                .publish_subscribe(iox2.Slice[ctypes.c_float])
                .user_header(header)
                .open()
            )
        except iox2.PublishSubscribeOpenError as e:
            if "DoesNotExist" not in repr(e):
                raise _ipc(f"opening topic {topic!r}", e) from e
            if time.monotonic() >= deadline:
                raise errors.ServerGone(f"no streaming server on topic {topic!r}") from e
            time.sleep(0.01)


def _dims(svc, bridged_ok: bool = False) -> Dict[str, str]:
    attrs = {a.key.to_string(): a.value.to_string() for a in svc.attributes.values}
    if bridged_ok and not attrs:
        # bridged from another host (the Zenoh link): type names, no attributes
        return attrs
    if attrs.get(ATTR_PROTOCOL) != str(PROTOCOL_VERSION):
        raise errors.ProtocolMismatch(
            f"the server speaks protocol {attrs.get(ATTR_PROTOCOL)!r}, this client {PROTOCOL_VERSION}"
        )
    return attrs


def _wait_for(ready, topic: str, connect_timeout: float):
    """Waits for a server's port on the topic (connected means served)."""
    deadline = time.monotonic() + connect_timeout
    while not ready():
        if time.monotonic() >= deadline:
            raise errors.ServerGone(f"no streaming server on topic {topic!r}")
        time.sleep(0.005)


def _event(node, name: str):
    try:
        return node.service_builder(iox2.ServiceName.new(name)).event().open()
    except iox2.EventOpenError as e:
        raise errors.ServerGone(f"event {name!r} not there") from e


class _Endpoint(_Closing):
    """`_PORTS` in creation order, released newest first, then the node (idempotent); a
    context manager."""

    _PORTS: tuple = ()

    def close(self):
        _delete_ports([getattr(self, name, None) for name in self._PORTS])
        for name in self._PORTS:
            setattr(self, name, None)
        self._node = None


class ObservationPublisher(_Endpoint):
    """Publishes one source's observations: `publish(obs) -> seq`. `obs` is one observation
    or a `[count, obs_dim]` batch (count ≤ 64). A full server buffer is retried until
    `timeout` (then `Timeout`); no subscribing server is `ServerGone`."""

    _PORTS = ("_pub", "_wake")

    def __init__(
        self,
        topic: str,
        source_id: int,
        timeout: float = 1.0,
        connect_timeout: float = 5.0,
        domain: Optional[str] = None,
        iox_root: Optional[str] = None,
    ):
        self.topic, self.source_id, self.timeout = topic, int(source_id), timeout
        self.seq = 0
        self._node = _node(domain, iox_root)
        try:
            self._svc = _open_topic(self._node, topic, ObservationHeader, connect_timeout)
            _wait_for(lambda: self._svc.dynamic_config.number_of_subscribers > 0, topic, connect_timeout)
            self.obs_dim = int(_dims(self._svc)[ATTR_OBS_DIM])
            self._pub = (
                self._svc.publisher_builder()
                .initial_max_slice_len(MAX_BATCH * self.obs_dim)
                .create()
            )
            self._wake_svc = _event(self._node, f"{topic}/wake")
            self._wake = self._wake_svc.notifier_builder().create()
        except errors.ClientError:
            self.close()
            raise
        except Exception as e:  # noqa: BLE001
            self.close()
            raise _ipc("creating the publisher", e) from e

    def publish(self, obs, timestamp_unix_ns: Optional[int] = None) -> int:
        o = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1)
        count = o.shape[0] // max(self.obs_dim, 1)
        if count == 0 or count > MAX_BATCH or count * self.obs_dim != o.shape[0]:
            raise errors.DimMismatch("observations (rows of obs_dim, at most 64)", self.obs_dim, o.shape[0])
        self.seq += 1
        ts = time.time_ns() if timestamp_unix_ns is None else int(timestamp_unix_ns)
        start = time.monotonic()
        while True:
            sample = self._pub.loan_slice_uninit(o.shape[0])
            h = sample.user_header().contents
            h.protocol, h.count, h.source_id, h.seq, h.timestamp_unix_ns = (
                PROTOCOL_VERSION,
                count,
                self.source_id,
                self.seq,
                ts,
            )
            ctypes.memmove(sample.payload_ptr, o.ctypes.data, o.nbytes)
            delivered = sample.assume_init().send()
            if delivered:
                break
            if self._svc.dynamic_config.number_of_subscribers == 0:
                raise errors.ServerGone(f"no server subscribes to {self.topic!r}")
            if time.monotonic() - start >= self.timeout:
                raise errors.Timeout(f"the server's buffer stayed full for {self.timeout} s")
            time.sleep(0)
        if self._wake_svc.dynamic_config.number_of_listeners > 0:
            self._wake.notify()
        return self.seq



@dataclass
class StreamAction:
    """One action sample: which observation it answers, the model version, the actions
    (`[count, act_dim]`, empty unless `status == Status.OK`), and whether it is a replay for
    a late subscriber."""

    source_id: int
    seq: int
    timestamp_unix_ns: int
    model_version: int
    server_ns: int
    status: int
    actions: np.ndarray
    replay: bool


class ActionSubscriber(_Endpoint):
    """Receives the actions a streaming server publishes: `receive() -> StreamAction`
    (waits up to `timeout`, spinning or sleeping on the server's wake-up event). Replays of
    actions already seen are skipped; `gaps` counts sequence numbers a source skipped."""

    _PORTS = ("_sub", "_listener")

    def __init__(
        self,
        topic: str,
        wait: str = "block",
        timeout: float = 1.0,
        connect_timeout: float = 5.0,
        domain: Optional[str] = None,
        iox_root: Optional[str] = None,
    ):
        self.topic, self.timeout = topic, timeout
        self.gaps = 0
        self._seen: Dict[int, int] = {}
        self._node = _node(domain, iox_root)
        self._listener = None
        try:
            self._svc = _open_topic(self._node, topic, ActionHeader, connect_timeout)
            _wait_for(lambda: self._svc.dynamic_config.number_of_publishers > 0, topic, connect_timeout)
            self.act_dim = int(_dims(self._svc, bridged_ok=True).get(ATTR_ACT_DIM, 0))
            self._sub = self._svc.subscriber_builder().create()
            if wait == "block":
                self._listener = _event(self._node, f"{topic}/wake").listener_builder().create()
        except errors.ClientError:
            self.close()
            raise
        except Exception as e:  # noqa: BLE001
            self.close()
            raise _ipc("creating the subscriber", e) from e

    def try_receive(self) -> Optional[StreamAction]:
        while True:
            sample = self._sub.receive()
            if sample is None:
                return None
            h = ActionHeader.from_buffer_copy(sample.user_header().contents)
            self.act_dim = self.act_dim or int(h.act_dim)
            n = h.count * h.act_dim
            values = np.zeros(n, dtype=np.float32)
            if n:
                ctypes.memmove(values.ctypes.data, sample.payload_ptr, 4 * n)
            sample.delete()
            replay = bool(h.flags & ACTION_REPLAY)
            last = self._seen.get(h.source_id)
            if replay and last is not None and h.seq <= last:
                continue
            if last is not None and h.seq > last + 1:
                self.gaps += h.seq - last - 1
            if last is None or h.seq > last:
                self._seen[h.source_id] = h.seq
            return StreamAction(
                int(h.source_id),
                int(h.seq),
                int(h.timestamp_unix_ns),
                int(h.model_version),
                int(h.server_ns),
                int(h.status),
                values.reshape(h.count, h.act_dim) if n else values,
                replay,
            )

    def receive(self) -> StreamAction:
        start = time.monotonic()
        while True:
            a = self.try_receive()
            if a is not None:
                return a
            left = self.timeout - (time.monotonic() - start)
            if left <= 0:
                raise errors.Timeout(f"no action within {self.timeout} s")
            if self._listener is not None:
                self._listener.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.05)))



__all__ = ["ObservationPublisher", "ActionSubscriber", "StreamAction", "Status"]
