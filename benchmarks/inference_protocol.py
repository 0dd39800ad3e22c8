"""The Open Inference Protocol's per-request cost next to ``/depth``, side by side in one run.

    python benchmarks/inference_protocol.py [--requests 30] [--working 192x256]

One live server on the bundled model; the sample scene's three views (640x480 JPEGs, N = 2) sent
alternately to ``POST /depth?format=npz`` (multipart) and to ``POST /v2/models/mvs2d/infer``
with ``tritonclient.http`` (binary tensors in and out), one request at a time. Prints the CPU,
each route's median and p90 latency, and /v2's median overhead over /depth (absolute and as a
share). Not part of CI.
"""

import argparse
import io
import json
import statistics
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import tritonclient.http as triton

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from live_server import running_server  # noqa: E402

from model_export.validation import cpu_model  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

from fixtures import example_views  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=30)
    parser.add_argument("--working", default="192x256")
    args = parser.parse_args()
    print(f"CPU: {cpu_model()}")
    views = example_views()
    height, width = (int(v) for v in args.working.split("x"))
    meta = {"intrinsics": views["K"].tolist(), "poses": views["poses"].tolist()}
    meta |= {"pose_convention": "camera_to_world", "working_resolution": [height, width]}
    files = [("source", ("s.jpg", views["jpegs"][0], "image/jpeg"))]
    files += [
        ("references", (f"r{i}.jpg", j, "image/jpeg")) for i, j in enumerate(views["jpegs"][1:])
    ]
    arrays = {
        "source": np.array(views["jpegs"][:1], dtype=np.object_),
        "references": np.array(views["jpegs"][1:], dtype=np.object_),
        "intrinsics": views["K"].astype(np.float64),
        "poses": views["poses"].astype(np.float64),
    }
    parameters = {"pose_convention": "camera_to_world", "working_resolution": args.working}
    seconds: dict[str, list[float]] = {"/depth": [], "/v2": []}
    with running_server(BUNDLED_MODEL) as (url, _), httpx.Client(timeout=120) as http:
        client = triton.InferenceServerClient(url.removeprefix("http://"), network_timeout=120)
        outputs = [
            triton.InferRequestedOutput(n, binary_data=True) for n in ("depth", "confidence")
        ]

        def v2() -> np.ndarray:
            inputs = []
            for name, array in arrays.items():
                kind = "BYTES" if array.dtype == np.object_ else "FP64"
                tensor = triton.InferInput(name, list(array.shape), kind)
                tensor.set_data_from_numpy(array, binary_data=True)
                inputs.append(tensor)
            return client.infer("mvs2d", inputs, outputs=outputs, parameters=parameters).as_numpy(
                "depth"
            )

        def depth() -> np.ndarray:
            answer = http.post(
                f"{url}/depth?format=npz", files=files, data={"metadata": json.dumps(meta)}
            )
            answer.raise_for_status()
            return np.load(io.BytesIO(answer.content))["depth"]

        np.testing.assert_allclose(v2(), depth(), rtol=1e-3)  # the same answer (and a warm-up)
        for _ in range(args.requests):
            for name, call in (("/depth", depth), ("/v2", v2)):
                started = time.perf_counter()
                call()
                seconds[name].append(time.perf_counter() - started)
    for name, values in seconds.items():
        values.sort()
        p90 = values[int(0.9 * (len(values) - 1))]
        print(
            f"{name:7} median {1000 * statistics.median(values):7.1f} ms  p90 {1000 * p90:7.1f} ms"
        )
    base, v2_median = statistics.median(seconds["/depth"]), statistics.median(seconds["/v2"])
    print(
        f"/v2 overhead: {1000 * (v2_median - base):+.1f} ms per request "
        f"({100 * (v2_median / base - 1):+.1f}% of /depth), {args.requests} requests each, {args.working}"
    )


if __name__ == "__main__":
    main()
