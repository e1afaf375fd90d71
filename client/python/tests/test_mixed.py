"""Two Python controllers and one Rust controller on one server at the same time, every
answer checked against the model."""

import subprocess
import sys

from conftest import HANG, binary, model_file

PY_CONTROLLER = r"""
import sys, numpy as np, srpo_client
from srpo_client.reference import ReferencePolicy
service, domain, root, model, seed = sys.argv[1:6]
ref = ReferencePolicy(model)
rng = np.random.default_rng(int(seed))
wrong = 0
with srpo_client.PolicyClient(service, domain=domain, iox_root=root, wait="block", timeout=60.0) as c:
    for _ in range(3000):
        obs = rng.normal(size=c.obs_dim).astype(np.float32)
        a, v = c.act(obs)
        wrong += int(v != 1 or np.max(np.abs(a - ref.act(obs))) > 1e-6)
print(wrong)
sys.exit(1 if wrong else 0)
"""


def test_python_and_rust_controllers_share_one_server(server, hopper_models):
    s = server()
    model = str(model_file(hopper_models))
    py = [subprocess.Popen([sys.executable, "-c", PY_CONTROLLER, s.service, s.domain, s.root, model, str(i)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (1, 2)]
    rust = subprocess.Popen([str(binary("check_client")), "--service", s.service, "--model", model,
                             "--n", "3000", "--wait", "block", "--domain", s.domain, "--iox-root", s.root],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outputs = []
    for p in py + [rust]:
        out, err = p.communicate(timeout=HANG)
        assert p.returncode == 0, f"{p.args[:3]}: {out} {err}"
        outputs.append(out)
    assert [o.strip() for o in outputs[:2]] == ["0", "0"], outputs
    assert '"wrong":0' in outputs[2].replace(" ", ""), outputs[2]
    assert s.alive()
