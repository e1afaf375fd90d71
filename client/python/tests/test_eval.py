"""srpo-eval end to end: gymnasium episodes through a real server."""

import importlib.util
import json
import os
import subprocess
import sys

import pytest

from conftest import HANG, Server, binary

# scripts/test.sh sets SRPO_REQUIRE_GYM=1 (it installs gymnasium): there a missing gymnasium fails
needs_gym = pytest.mark.skipif(
    importlib.util.find_spec("gymnasium") is None and not os.environ.get("SRPO_REQUIRE_GYM"),
    reason="gymnasium not installed",
)


@pytest.fixture(scope="module")
def pendulum_models(tmp_path_factory):
    """A Pendulum-v1 policy trained by srpo-train on its built-in dataset (short stages)."""
    out = tmp_path_factory.mktemp("pendulum")
    subprocess.run([str(binary("srpo-train")), "--builtin", "pendulum-medium", "--preset", "tiny",
                    "--behavior-steps", "300", "--critic-steps", "300", "--policy-steps", "300",
                    "--no-progress", "--out", str(out)], check=True, capture_output=True)
    return out


@needs_gym
@pytest.mark.parametrize("wait", ["spin", "block"])
def test_srpo_eval_on_pendulum_reports_return_versions_and_latency(pendulum_models, iox, tmp_path, wait):
    domain, root = iox
    s = Server(pendulum_models, "pytest/pendulum", domain, root, tmp_path / "server.log", "--wait", "block")
    try:
        run = subprocess.run([sys.executable, "-m", "srpo_client.eval", "--service", s.service,
                              "--env", "Pendulum-v1", "--episodes", "2", "--json", "--wait", wait,
                              "--domain", domain, "--iox-root", str(root)],
                             capture_output=True, text=True, timeout=HANG)
        assert run.returncode == 0, run.stderr
        report = json.loads(run.stdout)
        assert set(report) >= {"return_mean", "return_std", "normalized_score", "model_versions", "latency_us"}
        assert -2000 < report["return_mean"] <= 0  # Pendulum's rewards are ≤ 0 per step
        assert report["normalized_score"] is None  # no D4RL reference for Pendulum
        assert report["model_versions"] and all(v >= 1 for v in report["model_versions"])
        assert 0 < report["latency_us"]["p50"] <= report["latency_us"]["p99"]
        # the server's time per request is inside each round trip
        assert 0 < report["server_compute_us"]["p50"] <= report["latency_us"]["p50"]
    finally:
        s.stop()


def test_srpo_eval_explains_a_missing_server(iox):
    domain, root = iox
    run = subprocess.run([sys.executable, "-m", "srpo_client.eval", "--service", "pytest/none",
                          "--env", "Pendulum-v1", "--episodes", "1", "--domain", domain, "--iox-root", str(root)],
                         capture_output=True, text=True, timeout=HANG)
    assert run.returncode == 1
    assert "error:" in run.stderr


def test_srpo_eval_help_needs_no_gymnasium():
    run = subprocess.run([sys.executable, "-m", "srpo_client.eval", "--help"], capture_output=True, text=True)
    assert run.returncode == 0 and "--episodes" in run.stdout
