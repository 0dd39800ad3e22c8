"""Start the real ``mvs2d-serve`` (uvicorn) on 127.0.0.1 for HTTP tests."""

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running_server(model: Path, timeout: float = 120.0, **settings: object):
    """Yield (base_url, process) once /readyz answers 200; SIGTERM and wait on exit.

    ``settings`` become MVS2D_* environment variables (e.g. queue_size=2).
    """
    port = free_port()
    log = tempfile.NamedTemporaryFile("w+", prefix="mvs2d-", suffix=".log", delete=False)  # noqa: SIM115
    env = dict(
        os.environ, MVS2D_THREADS="2", **{f"MVS2D_{k.upper()}": str(v) for k, v in settings.items()}
    )
    process = subprocess.Popen(
        [sys.executable, "-m", "service", "--model", str(model), "--port", str(port)],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        text=True,
    )
    base_url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if process.poll() is not None:
                raise RuntimeError(
                    f"server exited with {process.returncode}: {Path(log.name).read_text()}"
                )
            try:
                if httpx.get(f"{base_url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("server did not become ready")
            time.sleep(0.2)
        process.log_path = Path(log.name)
        yield base_url, process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
