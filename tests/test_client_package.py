"""The client SDK installs alone (no torch, no server code) and its own tests pass there."""

import os
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np

from service.engine import DepthEngine, EngineOptions

from fixtures import example_query

ROOT = Path(__file__).resolve().parents[1]


def test_client_alone(tmp_path: Path, exported_models) -> None:
    model = exported_models("scannet")
    engine = DepthEngine(model, EngineOptions(intra_op_threads=2, provider="cpu", precision="fp32"))
    expected = engine.estimate(example_query(working_resolution=(96, 128)))
    np.savez(tmp_path / "expected.npz", depth=expected.depth, confidence=expected.confidence)

    environment = tmp_path / "client-env"
    venv.create(environment, with_pip=True)
    python = environment / "bin" / "python"
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "-q", f"{ROOT / 'clients' / 'python'}[test]"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert install.returncode == 0, install.stderr[-3000:]
    probe = subprocess.run(
        [
            str(python),
            "-c",
            "import importlib.util as u; "
            "print([m for m in ('torch', 'service', 'onnxruntime', 'fastapi') if u.find_spec(m)])",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert probe.stdout.strip() == "[]", probe.stdout + probe.stderr

    env = dict(
        os.environ,
        MVS2D_SERVER_PYTHON=sys.executable,
        MVS2D_TEST_MODEL=str(model),
        MVS2D_EXPECTED_DEPTH=str(tmp_path / "expected.npz"),
    )
    env.pop("PYTHONPATH", None)
    done = subprocess.run(
        [
            str(python),
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            str(ROOT / "clients" / "python" / "tests"),
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
        env=env,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert " passed" in done.stdout and "failed" not in done.stdout
