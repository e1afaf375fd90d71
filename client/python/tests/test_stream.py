"""The streaming helpers against a real `srpo-server --mode stream`: Python publishers and
subscribers, batches, a Rust-computed action equal to the numpy reference."""

import numpy as np

import srpo_client
from conftest import model_file
from srpo_client.reference import ReferencePolicy


def endpoints(s, **kw):
    common = dict(domain=s.domain, iox_root=s.root, **kw)
    return common


def test_two_python_sources_get_every_action_in_order_and_right(server, hopper_models):
    s = server("block", "--mode", "stream")
    ref = ReferencePolicy(model_file(hopper_models))
    rng = np.random.default_rng(9)
    obs = {src: rng.normal(size=(500, 11)).astype(np.float32) for src in (1, 2)}
    with srpo_client.ActionSubscriber(f"{s.service}/actions", **endpoints(s)) as sub, \
            srpo_client.ObservationPublisher(f"{s.service}/obs", 1, **endpoints(s)) as p1, \
            srpo_client.ObservationPublisher(f"{s.service}/obs", 2, **endpoints(s)) as p2:
        assert p1.obs_dim == 11 and sub.act_dim == 3
        got = {1: [], 2: []}
        for i in range(500):
            p1.publish(obs[1][i])
            p2.publish(obs[2][i])
            while sum(len(v) for v in got.values()) < 2 * (i + 1):
                a = sub.receive()
                assert a.status == srpo_client.wire.Status.OK and not a.replay
                got[a.source_id].append(a)
        for src in (1, 2):
            assert [a.seq for a in got[src]] == list(range(1, 501))
            worst = max(float(np.max(np.abs(a.actions[0] - ref.act(obs[src][a.seq - 1])))) for a in got[src])
            assert worst <= 1e-6, worst
        assert sub.gaps == 0
        # a batch of 8 observations is one sample, eight actions
        batch = rng.normal(size=(8, 11)).astype(np.float32)
        seq = p1.publish(batch)
        a = sub.receive()
        assert (a.source_id, a.seq, a.actions.shape) == (1, seq, (8, 3))
        assert np.max(np.abs(a.actions - np.stack([ref.act(o) for o in batch]))) <= 1e-6


def test_a_publisher_without_a_streaming_server_is_server_gone(server):
    s = server("block")  # request-response only: no topics
    try:
        srpo_client.ObservationPublisher(f"{s.service}/obs", 1, connect_timeout=0.2, **endpoints(s))
    except srpo_client.ServerGone:
        pass
    else:
        raise AssertionError("publisher connected to a topic nobody serves")
