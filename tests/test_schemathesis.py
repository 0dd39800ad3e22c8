"""schemathesis against the live OpenAPI schema: no 5xx, responses as documented."""

import shutil
import subprocess

from live_server import running_server


def test_no_server_errors_and_no_schema_violations(exported_models) -> None:
    with running_server(exported_models("scannet")) as (url, _):
        command = [shutil.which("st") or "st", "run", f"{url}/openapi.json", "--checks", "all"]
        # Schema-valid is not enough for a 2xx: random bytes are a valid "binary" image and random
        # matrices valid "intrinsics"; such requests must be refused with a 4xx, which is checked.
        command += ["--exclude-checks", "positive_data_acceptance"]
        command += ["--max-examples", "25", "--generation-deterministic", "--request-timeout", "60"]
        done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-4000:]
    assert "Unresolvable references" not in done.stdout
