"""Build-and-serve check of the Docker image with a ``container-build`` script (buildah).

    python deploy/container_smoke.py [--tag localhost/mvs2d:dev] [--no-build]

Builds the image, checks that ``pip list`` inside shows no torch, starts ``mvs2d-serve`` inside
it (the container shares the host's network), waits for /readyz (the cold start), sends the
sample scene (``examples/room``) with the client SDK, and compares the depth with the in-process engine on the
same bundled model. Prints the image size, the cold start and one request's latency in the image
and outside. Needs the client package (``pip install -e clients/python``) and the build script
at ``$MVS2D_CONTAINER_BUILD`` (default: ``shared/tools/container-build`` beside the clone). Not
part of CI.
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "clients" / "python")]

from live_server import free_port  # noqa: E402

from mvs2d_client import Client  # noqa: E402
from service.engine import DepthEngine, DepthQuery  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

from fixtures import EXAMPLE, example_views  # noqa: E402

BUILD = Path(
    os.environ.get("MVS2D_CONTAINER_BUILD", ROOT.parent / "shared" / "tools" / "container-build")
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tag", default="localhost/mvs2d:dev")
    parser.add_argument("--no-build", action="store_true")
    args = parser.parse_args()
    if not args.no_build:
        subprocess.run([str(BUILD), "-t", args.tag, str(ROOT)], check=True, cwd=ROOT)
    size = subprocess.run(
        ["buildah", "images", "--format", "{{.Size}}", args.tag],
        capture_output=True,
        text=True,
        env={"STORAGE_DRIVER": "vfs", "PATH": "/usr/bin:/bin:/usr/sbin:/sbin"},
    ).stdout.strip()
    packages = subprocess.run(
        [str(BUILD), "-t", args.tag, "--run", "pip list --format=freeze", str(ROOT)],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout
    names = [line.split("==")[0].lower() for line in packages.splitlines() if "==" in line]
    assert "torch" not in names and "onnxruntime" in names, names
    port = free_port()
    # The host sees the container's processes, so it stops the server by its command line:
    # a signal to `buildah run` does not reach it.
    serve = f"mvs2d-serve --port {port}"
    started = time.monotonic()
    server = subprocess.Popen(
        [
            str(BUILD),
            "-t",
            args.tag,
            "--run",
            f"MVS2D_THREADS=2 timeout 600 {serve}",
            str(ROOT),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if server.poll() is not None or time.monotonic() - started > 600:
                raise RuntimeError("the server in the image did not become ready")
            time.sleep(0.2)
        cold_start = time.monotonic() - started
        f = example_views()
        paths = [EXAMPLE / "rgb" / f"{i:06d}.jpg" for i in (0, 1, 2)]
        with Client(url) as client:
            client.depth(paths[0], paths[1:], f["K"], f["poses"], "camera_to_world")  # warm up
            t0 = time.perf_counter()
            result = client.depth(paths[0], paths[1:], f["K"], f["poses"], "camera_to_world")
            in_image = time.perf_counter() - t0
            model = client.model()
    finally:
        subprocess.run(["pkill", "-TERM", "-f", serve], check=False)
        server.wait(timeout=60)
    deadline = time.monotonic() + 30  # the server drains, then exits
    while left := subprocess.run(["pgrep", "-f", serve], capture_output=True).stdout.split():
        assert time.monotonic() < deadline, f"the server in the image still runs: pids {left}"
        time.sleep(0.5)
    engine = DepthEngine(BUNDLED_MODEL)
    images = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    t0 = time.perf_counter()
    expected = engine.estimate(
        DepthQuery(images[0], images[1:], f["K"], f["poses"], "camera_to_world")
    )
    outside = time.perf_counter() - t0
    difference = float(np.abs(result.depth - expected.depth).max())
    print(f"image {args.tag}: {size}; pip list: {len(names)} packages, no torch")
    print(f"model {model['id']} ({model['variant']}, {model['weights']})")
    print(
        f"execution path in the image: {model['execution']['path']} ({model['execution']['reason']})"
    )
    print(f"cold start to /readyz: {cold_start:.1f} s (buildah run, includes container start)")
    print(
        f"one 640x480 request with 2 references (default working resolution) through the SDK: "
        f"{in_image:.3f} s in the image, {outside:.3f} s in-process outside"
    )
    print(f"max |depth in image - in-process depth| = {difference:.2e}")
    assert difference < 1e-4


if __name__ == "__main__":
    main()
