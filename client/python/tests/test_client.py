"""PolicyClient against a real srpo-server: answers equal the forward pass, typed errors for
bad input, the server unharmed, clean timeouts."""

import numpy as np
import pytest

import srpo_client
from conftest import HANG, model_file
from srpo_client.reference import ReferencePolicy


@pytest.mark.parametrize("wait", ["spin", "block"])
def test_ten_thousand_requests_equal_the_forward_pass(server, hopper_models, wait):
    s = server("block" if wait == "block" else "spin")
    ref = ReferencePolicy(model_file(hopper_models))
    rng = np.random.default_rng(3)
    with s.client(wait=wait) as c:
        assert (c.obs_dim, c.act_dim) == (11, 3)
        worst = 0.0
        for _ in range(10_000):
            obs = rng.normal(size=11).astype(np.float32)
            action, version = c.act(obs)
            assert version == 1
            assert action.shape == (3,)
            worst = max(worst, float(np.max(np.abs(action - ref.act(obs)))))
        assert worst <= 1e-6, worst


def test_bad_input_gets_typed_errors_and_the_server_keeps_serving(server):
    s = server()
    with s.client() as c:
        good = np.full(11, 0.1, dtype=np.float32)
        expected, _ = c.act(good)
        with pytest.raises(srpo_client.DimMismatch):
            c.act(np.zeros(5))  # caught before sending
        with pytest.raises(srpo_client.WrongObsLen) as e:
            c.act_unchecked(np.zeros(5))  # the server's own check
        assert e.value.status_name == "wrong_obs_len"
        for bad in (np.nan, np.inf, -np.inf):
            obs = good.copy()
            obs[4] = bad
            with pytest.raises(srpo_client.NonFinite):
                c.act(obs)
        with pytest.raises(srpo_client.Rejected) as e:
            c.act_unchecked(good, protocol=99)
        assert e.value.status_name == "bad_protocol"
        again, version = c.act(good)
        assert version == 1 and np.array_equal(again, expected)
    assert s.alive()


def test_no_server_is_a_clean_server_gone_and_a_dead_one_too(server, iox):
    domain, root = iox
    with pytest.raises(srpo_client.ServerGone):
        srpo_client.PolicyClient("pytest/nobody", domain=domain, iox_root=str(root), connect_timeout=0.2)
    s = server()
    c = s.client(timeout=0.5)
    c.act(np.zeros(11))
    s.stop()
    with pytest.raises((srpo_client.ServerGone, srpo_client.Timeout)):
        for _ in range(100):  # the first requests may still find the stopping server
            c.act(np.zeros(11))
    c.close()
    c.close()  # idempotent
    with pytest.raises(srpo_client.ClientError, match="closed"):
        c.act(np.zeros(11))


def test_a_client_cleans_up_a_killed_server_and_reads_server_gone(server):
    # kill -9 leaves the server's port registered; the client's first timeout cleans up the
    # dead server's node (clients clean dead servers only) and then sees no server
    s = server()
    c = s.client(timeout=0.2)
    c.act(np.zeros(11))
    s.proc.kill()
    s.proc.wait()
    with pytest.raises(srpo_client.ServerGone):
        c.act(np.zeros(11))
    c.close()


def test_srpo_ping_reports_percentiles(server):
    import json
    import subprocess
    import sys

    s = server()
    run = subprocess.run([sys.executable, "-m", "srpo_client.ping", "--service", s.service, "-n", "500",
                          "--json", "--domain", s.domain, "--iox-root", s.root],
                         capture_output=True, text=True, timeout=HANG)
    assert run.returncode == 0, run.stderr
    r = json.loads(run.stdout)
    assert r["n"] == 500 and 0 < r["p50_us"] <= r["p99_us"] <= r["p999_us"]
