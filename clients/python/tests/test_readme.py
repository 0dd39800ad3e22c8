"""The README's example runs as written from the repository root (against the test server)."""

import os
import re
from pathlib import Path

from conftest import REPO

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_example_runs(server, capsys) -> None:
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.DOTALL).group(1)
    cwd = os.getcwd()
    os.chdir(REPO)
    try:
        exec(compile(code.replace("http://127.0.0.1:8000", server.url), str(README), "exec"), {})
    finally:
        os.chdir(cwd)
    assert "(480, 640) m scannet-" in capsys.readouterr().out
