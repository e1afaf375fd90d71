"""The ctypes mirrors match the Rust wire types byte for byte (sizes, alignments, offsets)
and the constants, as `srpo-client wire-layout` reports them. (Type names are checked by
iceoryx2 itself when a client opens the service: test_client.py opens real services.)"""

import ctypes
import json
import subprocess

from conftest import binary
from srpo_client import wire


def rust_layout():
    out = subprocess.run([str(binary("srpo-client")), "wire-layout"], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def test_ctypes_mirrors_have_the_rust_layout():
    layout = rust_layout()
    for name, cls in [("RequestHeader", wire.RequestHeader), ("PolicyResponse", wire.PolicyResponse),
                      ("ObservationHeader", wire.ObservationHeader), ("ActionHeader", wire.ActionHeader)]:
        rust = layout["types"][name]
        assert ctypes.sizeof(cls) == rust["size"], name
        assert ctypes.alignment(cls) == rust["align"], name
        fields = {f: getattr(cls, f).offset for f, _ in cls._fields_}
        assert fields == rust["fields"], name


def test_constants_and_status_codes_match():
    layout = rust_layout()
    assert wire.PROTOCOL_VERSION == layout["protocol_version"]
    assert wire.MAX_ACT == layout["max_act"]
    assert wire.MAX_OBS == layout["max_obs"]
    assert wire.MAX_BATCH == layout["max_batch"]
    assert wire.ACTION_REPLAY == layout["action_replay"]
    assert wire.SERVER_NODE_NAME == layout["server_node_name"]
    assert (wire.ATTR_OBS_DIM, wire.ATTR_ACT_DIM, wire.ATTR_PROTOCOL) == (
        layout["attributes"]["obs_dim"], layout["attributes"]["act_dim"], layout["attributes"]["protocol"])
    assert {v: k for k, v in wire.Status.NAMES.items()} == layout["statuses"]
    names = wire.service_names("")
    assert names["wake_server"] == layout["service_suffixes"]["wake_server"]
    assert names["wake_clients"] == layout["service_suffixes"]["wake_clients"]


def test_type_names_are_the_rust_ones(server):
    # iceoryx2 compares type name, size and alignment when a port opens a service: the real
    # mirrors open the Rust server's service, a mirror with another name is refused
    import iceoryx2 as iox2

    from srpo_client.client import iceoryx_config

    s = server()
    node = (iox2.NodeBuilder.new().config(iceoryx_config(s.domain, s.root))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled).create(iox2.ServiceType.Ipc))

    def open_with(header, response):
        return (node.service_builder(iox2.ServiceName.new(s.service))
                .request_response(iox2.Slice[ctypes.c_float], response).request_header(header).open())

    class OldHeader(wire.RequestHeader):
        @staticmethod
        def type_name() -> str:
            return "srpo.RequestHeader.v0"

    class OldResponse(wire.PolicyResponse):
        @staticmethod
        def type_name() -> str:
            return "srpo.PolicyResponse.v0"

    open_with(wire.RequestHeader, wire.PolicyResponse)
    for header, response in [(OldHeader, wire.PolicyResponse), (wire.RequestHeader, OldResponse)]:
        try:
            open_with(header, response)
        except iox2.RequestResponseOpenError as e:
            assert "Incompatible" in repr(e), repr(e)
        else:
            raise AssertionError(f"{header.type_name()} / {response.type_name()} opened the service")
