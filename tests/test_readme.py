"""The READMEs' examples run as written: every shell block of the README and the client's README
that calls ``curl`` or ``mvs2d-client``, from a folder laid out like the repository root, against a live server on the
bundled model; the sample's depth is close to its ground truth."""

import os
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import cv2
import numpy as np
import pytest
from live_server import running_server

from model_export.metrics import depth_metrics
from service.settings import BUNDLED_MODEL

from fixtures import EXAMPLE, ROOT

READMES = (ROOT / "README.md", ROOT / "clients" / "python" / "README.md")
LOCAL = "http://127.0.0.1:8000"


def shell_blocks(text: str) -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", text, re.DOTALL)
    return [b for b in blocks if re.search(r"^(curl|mvs2d-client)\b", b, re.MULTILINE)]


@pytest.mark.skipif(shutil.which("curl") is None, reason="the README's example uses curl")
def test_the_readme_quick_start_runs_as_written(tmp_path: Path) -> None:
    blocks = [block for readme in READMES for block in shell_blocks(readme.read_text())]
    assert len(blocks) >= 3 and LOCAL in blocks[0]
    work = tmp_path / "root"
    work.mkdir()
    for name in ("examples", "clients"):  # what the blocks read; what they write stays here
        (work / name).symlink_to(ROOT / name)
    environment = tmp_path / "env"  # the client installs into a fresh venv, as a user's would
    venv.create(environment, with_pip=True)
    env = dict(os.environ, PATH=f"{environment / 'bin'}{os.pathsep}{os.environ['PATH']}")
    env.pop("PYTHONPATH", None)
    with running_server(BUNDLED_MODEL) as (url, _):
        env["MVS2D_SERVER"] = url  # the client's default server; curl's URL is replaced
        printed = ""
        for block in blocks:
            done = subprocess.run(
                ["bash", "-euo", "pipefail", "-c", block.replace(LOCAL, url)],
                cwd=work,
                env=env,
                capture_output=True,
                text=True,
                timeout=600,
            )
            assert done.returncode == 0, block + done.stdout[-3000:] + done.stderr[-3000:]
            printed += done.stdout
    for view in ("depth.png", "view1.png"):
        assert f"wrote {view} (640x480, model scannet_robust-" in printed
    assert printed.count("working resolution 384 wide x 288 high") == 2 + 3  # the model's default
    assert printed.count("4 frames written, 0 already done, 0 failed") == 3
    assert printed.count("depth metrics over 4 frames") == 3
    assert "1 unit = 0.0411324 m (auto: the median depth of 2153 sparse observations" in printed
    depth = cv2.imread(str(work / "depth.png"), cv2.IMREAD_UNCHANGED)
    truth = cv2.imread(str(EXAMPLE / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == truth.shape == (480, 640)
    metrics = depth_metrics(depth / 1000.0, truth / 1000.0, 0.3, 10.1)
    print(f"sample scene, view 000000: AbsRel {metrics['abs_rel']:.4f}", file=sys.stderr)
    assert metrics["abs_rel"] < 0.04 and metrics["delta_1.25"] > 0.98  # the README says 0.030
