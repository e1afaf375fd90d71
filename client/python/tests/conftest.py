"""Real processes for the Python tests: the workspace's binaries (`SRPO_BIN_DIR`, default
`target/debug` of this repository; `scripts/test.sh` builds them), a private iceoryx2 domain
and root per test, a model file made from the bundled fixture."""

import os
import pathlib
import shutil
import subprocess
import tempfile
import time
import uuid

import pytest

import srpo_client

REPO = pathlib.Path(__file__).resolve().parents[3]
BIN = pathlib.Path(os.environ.get("SRPO_BIN_DIR", REPO / "target" / "debug"))
# seconds a test waits for what must happen (a server up, a child finished) before calling it a
# hang: the waits return as soon as it happens, so a loaded machine passes, only later
HANG = 300


def binary(name: str) -> pathlib.Path:
    path = BIN / name
    if not path.exists():
        pytest.fail(f"{path} missing: build with `cargo build --workspace --bins` (or set SRPO_BIN_DIR)")
    return path


class Server:
    """srpo-server as a child process; stopped with SIGTERM (then killed) at the end."""

    def __init__(self, models, service, domain, root, log, *extra):
        self.service, self.domain, self.root = service, domain, str(root)
        self.log = log
        cmd = [str(binary("srpo-server")), "--models", str(models), "--service", service,
               "--domain", domain, "--iox-root", self.root, "--stats-secs", "0",
               "--cleanup-ms", "100", *extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(log, "w"))
        try:
            self._wait_until_up(log)
        except BaseException:
            # a server that never came up is not left running behind a failed test
            self.stop()
            raise

    def _wait_until_up(self, log):
        deadline = time.monotonic() + HANG
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"srpo-server exited ({self.proc.returncode}):\n{pathlib.Path(log).read_text()}")
            try:
                with self.client(connect_timeout=0.2):
                    return
            except srpo_client.ServerGone:
                if time.monotonic() > deadline:
                    pytest.fail(f"srpo-server did not come up:\n{pathlib.Path(log).read_text()}")

    def client(self, **kw):
        return srpo_client.PolicyClient(self.service, domain=self.domain, iox_root=self.root, **kw)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def iox():
    """(domain, root) private to one test; its files and shared memory are removed afterwards.
    The root is short on purpose: iceoryx2's event sockets live under it, and Unix socket
    paths are limited to 108 bytes (pytest's tmp_path is too deep)."""
    domain = "py" + uuid.uuid4().hex[:10]
    root = pathlib.Path(tempfile.mkdtemp(prefix="srpopy", dir="/tmp"))
    yield domain, root
    shutil.rmtree(root, ignore_errors=True)
    for f in pathlib.Path("/dev/shm").glob(f"srpo_{domain}_*"):
        f.unlink(missing_ok=True)


@pytest.fixture
def hopper_models(tmp_path):
    """A model directory with the hopper fixture policy (obs 11, act 3) as version 1."""
    models = tmp_path / "models"
    src = REPO / "testdata" / "srpo-hopper" / "policy_hopper_seed0.pth"
    subprocess.run([str(binary("srpo-model")), "import", str(src), "--out", str(models)],
                   check=True, capture_output=True)
    return models


@pytest.fixture
def server(tmp_path, iox, hopper_models):
    """A factory: server(wait='block', *extra_args) on the hopper model."""
    started = []

    def start(wait="block", *extra):
        domain, root = iox
        s = Server(hopper_models, f"pytest/{uuid.uuid4().hex[:8]}", domain, root,
                   tmp_path / f"server{len(started)}.log", "--wait", wait, *extra)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


def model_file(models) -> pathlib.Path:
    return sorted(pathlib.Path(models).glob("model-v*.safetensors"))[-1]
