"""The README's example runs as written (against the test server, on the real ScanNet frames)."""

import os
import re
from pathlib import Path

from conftest import SCANNET

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_example_runs(server, tmp_path: Path, capsys) -> None:
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.DOTALL).group(1)
    (tmp_path / "scene").symlink_to(SCANNET)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        exec(compile(code.replace("http://127.0.0.1:8000", server.url), str(README), "exec"), {})
    finally:
        os.chdir(cwd)
    assert "(480, 640) m scannet-" in capsys.readouterr().out
