"""The numpy reference of a model file's critic, against PyTorch's outputs for the upstream
hopper checkpoints, and the two critic diagnostics in scripts/ that are built on it."""

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import HANG, REPO, binary
from srpo_client.reference import ReferenceCritic

FIXTURES = REPO / "testdata" / "srpo-hopper"
SCRIPTS = REPO / "scripts"

needs_gym = pytest.mark.skipif(
    importlib.util.find_spec("gymnasium") is None and not os.environ.get("SRPO_REQUIRE_GYM"),
    reason="gymnasium not installed",
)


@pytest.fixture(scope="module")
def hopper(tmp_path_factory):
    """(model file carrying upstream's hopper behaviour model and critic, dataset .npz): one
    policy step of srpo-train on random hopper-sized data with the `.pth` checkpoints."""
    out = tmp_path_factory.mktemp("hopper")
    rng = np.random.default_rng(0)
    n = 400
    data = out / "hopper.npz"
    np.savez(data, observations=rng.standard_normal((n, 11)).astype(np.float32),
             actions=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
             next_observations=rng.standard_normal((n, 11)).astype(np.float32),
             rewards=rng.standard_normal(n).astype(np.float32), terminals=np.zeros(n, bool),
             timeouts=np.arange(n) % 100 == 99)
    subprocess.run([str(binary("srpo-train")), "--dataset", str(data), "--out", str(out / "models"),
                    "--preset", "tiny", "--reward-scale", "none", "--policy-steps", "1", "--no-progress",
                    "--behavior-ckpt", str(FIXTURES / "behavior_hopper_seed0.pth"),
                    "--critic-ckpt", str(FIXTURES / "critic_hopper_seed0.pth")],
                   check=True, capture_output=True)
    return out / "models" / "model-v00000001.safetensors", data


@pytest.fixture(scope="module")
def golden():
    with open(FIXTURES / "golden_hopper_seed0.json") as f:
        return json.load(f)


def test_reference_critic_matches_pytorch(hopper, golden):
    critic = ReferenceCritic(hopper[0])
    s = np.array(golden["inputs"]["s"])
    q, _ = critic.q(s, np.array(golden["inputs"]["a_data"]))
    for head, key in enumerate(["q_target_q1", "q_target_q2"]):
        np.testing.assert_allclose(q[head], np.array(golden[key])[:, 0], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(critic.v(s), np.array(golden["v"])[:, 0], rtol=1e-5, atol=1e-7)
    # SRPO's action gradient: d/da of the mean target head at the policy's action (autograd)
    _, g = critic.q(s, np.array(golden["policy_action"]))
    want = np.array(golden["srpo"]["dQ_da_meanTwinTarget"])
    np.testing.assert_allclose(g.mean(axis=0), want, rtol=1e-5, atol=1e-7)
    assert critic.reward_factor == 1.0  # --reward-scale none


def test_the_gradient_checks_combined_gradient_matches_finite_differences(hopper):
    sys.path.insert(0, str(SCRIPTS))
    try:
        from critic_gradient_check import q_and_grad
    finally:
        sys.path.remove(str(SCRIPTS))
    critic = ReferenceCritic(hopper[0])
    rng = np.random.default_rng(1)
    for reduce in ["mean", "min"]:
        for _ in range(5):
            s, a = rng.standard_normal(11), rng.uniform(-0.9, 0.9, 3)
            _, g = q_and_grad([critic, critic], s, a, reduce)
            h = 1e-6
            fd = [(q_and_grad([critic], s, a + h * e, reduce)[0] - q_and_grad([critic], s, a - h * e, reduce)[0])
                  / (2 * h) for e in np.eye(3)]
            np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-8, err_msg=reduce)


def test_critic_action_ranking_reports_on_a_model_file(hopper):
    model, data = hopper
    run = subprocess.run([sys.executable, str(SCRIPTS / "critic_action_ranking.py"), str(data), str(model),
                          "--states", "100"], capture_output=True, text=True, timeout=HANG)
    assert run.returncode == 0, run.stderr
    p = float(run.stdout.split("P(data beats uniform)")[1].split()[0])
    assert 0.0 <= p <= 1.0 and str(model) in run.stdout


@needs_gym
def test_critic_gradient_check_runs_in_the_simulator(hopper):
    run = subprocess.run([sys.executable, str(SCRIPTS / "critic_gradient_check.py"), str(hopper[0]),
                          "--env", "Hopper-v5", "--states", "4", "--horizon", "5"],
                         capture_output=True, text=True, timeout=HANG)
    assert run.returncode == 0, run.stderr
    assert "4 states, horizon 5, reward factor 1.0, 2 heads, mean" in run.stdout
    rows = [line for line in run.stdout.splitlines() if "along dQ/da" in line]
    assert len(rows) == 4 and "correlation" in run.stdout
