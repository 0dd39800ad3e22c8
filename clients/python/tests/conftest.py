"""Fixtures for the client tests: a real mvs2d server on 127.0.0.1.

The client is installed alone; the server runs in another Python that has the service
(``MVS2D_SERVER_PYTHON``, default this one) with the model ``MVS2D_TEST_MODEL``. The views come
from the sample scene the repository ships (``examples/room``).
"""

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[3]
EXAMPLE = REPO / "examples" / "room"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, **settings: object) -> None:
        model = os.environ.get("MVS2D_TEST_MODEL")
        if not model:
            pytest.fail(
                "set MVS2D_TEST_MODEL to an mvs2d ONNX model (tests/test_client_package.py does)"
            )
        python = os.environ.get("MVS2D_SERVER_PYTHON", sys.executable)
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = dict(
            os.environ,
            MVS2D_THREADS="2",
            **{f"MVS2D_{k.upper()}": str(v) for k, v in settings.items()},
        )
        log_path = Path(os.environ.get("TMPDIR", "/tmp")) / f"mvs2d-client-test-{self.port}.log"
        self.log = log_path.open("w")  # noqa: SIM115 (closed in stop())
        self.process = subprocess.Popen(
            [python, "-m", "service", "--model", model, "--port", str(self.port)],
            cwd=REPO,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout: float = 120) -> "Server":
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited: {Path(self.log.name).read_text()}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise RuntimeError("server not ready")

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.log.close()


@pytest.fixture(scope="session")
def server():
    # one exact arithmetic path (cpu/fp32): the tests compare depths across requests
    s = Server(queue_size=1, max_batch=1, provider="cpu", precision="fp32").wait_ready()
    yield s
    s.stop()


@pytest.fixture(scope="session")
def views() -> dict:
    """Three views of the sample scene: image paths, world-to-camera ``poses`` (its files store
    camera-to-world), the shared ``K``."""
    import numpy as np

    frames = (0, 1, 2)
    camera_to_world = np.stack([np.loadtxt(EXAMPLE / "pose" / f"{i:06d}.txt") for i in frames])
    return {
        "images": [EXAMPLE / "rgb" / f"{i:06d}.jpg" for i in frames],
        "poses": np.linalg.inv(camera_to_world),
        "K": np.loadtxt(EXAMPLE / "intrinsics.txt"),
    }
