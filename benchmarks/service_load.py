"""End-to-end latency and throughput of the HTTP service next to the in-process engine.

    python benchmarks/service_load.py [--model model.onnx] [--size 480 640] [--requests 40]

Starts ``mvs2d-serve`` on 127.0.0.1, sends the real ScanNet frames (multipart JPEGs, N = 2),
one client at a time and then from 8 concurrent clients, and prints requests/s, p50/p99 latency,
the engine's in-process time and throughput at the same size, and the server's memory (RSS)
before and after. Not part of CI.
"""

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from engine_vs_torch import _export_deterministic  # noqa: E402
from live_server import running_server  # noqa: E402

from service.engine import DepthEngine, DepthQuery, EngineOptions  # noqa: E402

from fixtures import SCANNET, scannet_frames  # noqa: E402


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640))
    parser.add_argument("--requests", type=int, default=40)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--max-batch", type=int, default=4, help="the server's MVS2D_MAX_BATCH")
    args = parser.parse_args()
    frames = scannet_frames()
    jpegs = [(SCANNET / "rgb" / f"{i:06d}.jpg").read_bytes() for i in (2, 3, 4)]
    meta = {
        "intrinsics": frames["K"].tolist(),
        "poses": frames["poses"].tolist(),
        "pose_convention": "world_to_camera",
        "working_resolution": list(args.size),
    }
    import json

    files = [("source", ("s.jpg", jpegs[0], "image/jpeg"))] + [
        ("references", (f"r{i}.jpg", j, "image/jpeg")) for i, j in enumerate(jpegs[1:])
    ]
    with tempfile.TemporaryDirectory() as folder:
        model = args.model or str(Path(folder) / "m.onnx")
        if not args.model:
            _export_deterministic(model)
        engine = DepthEngine(model, EngineOptions(intra_op_threads=2))
        images = [
            cv2.cvtColor(
                cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
            )
            for b in jpegs
        ]
        times = []
        for _ in range(max(5, args.requests // 4)):
            started = time.perf_counter()
            engine.estimate(
                DepthQuery(
                    images[0],
                    images[1:],
                    frames["K"],
                    frames["poses"],
                    "world_to_camera",
                    working_resolution=tuple(args.size),
                )
            )
            times.append(time.perf_counter() - started)
        in_process = statistics.median(times)
        del engine
        with running_server(Path(model), max_batch=args.max_batch) as (url, process):
            before = rss_mib(process.pid)
            with httpx.Client(timeout=300) as client:
                sequential = []
                for _ in range(max(5, args.requests // 4)):
                    started = time.perf_counter()
                    r = client.post(
                        f"{url}/depth?format=npz", files=files, data={"metadata": json.dumps(meta)}
                    )
                    r.raise_for_status()
                    sequential.append(time.perf_counter() - started)
            latencies, statuses, lock = [], [], threading.Lock()

            def worker(count: int) -> None:
                with httpx.Client(timeout=300) as client:
                    for _ in range(count):
                        started = time.perf_counter()
                        r = client.post(
                            f"{url}/depth?format=npz",
                            files=files,
                            data={"metadata": json.dumps(meta)},
                        )
                        with lock:
                            statuses.append(r.status_code)
                            if r.status_code == 200:
                                latencies.append(time.perf_counter() - started)
                        if r.status_code == 503:
                            time.sleep(float(r.headers.get("retry-after", "1")) / 4)

            per_client = max(1, args.requests // args.clients)
            threads = [
                threading.Thread(target=worker, args=(per_client,)) for _ in range(args.clients)
            ]
            started = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.perf_counter() - started
            after = rss_mib(process.pid)
    ok = statuses.count(200)
    print(
        f"size {args.size[0]}x{args.size[1]}, N=2, real ScanNet JPEGs, npz, max_batch {args.max_batch}"
    )
    print(f"in-process engine: {in_process:.3f} s median, {1 / in_process:.2f} req/s")
    seq = statistics.median(sequential)
    print(f"one client over HTTP: {seq:.3f} s median ({seq / in_process:.2f}x the in-process time)")
    rate = ok / wall
    print(f"{args.clients} clients: {ok} x 200, {statuses.count(503)} x 503 in {wall:.1f} s")
    print(f"  {rate:.2f} req/s = {rate * in_process:.2f}x the in-process throughput")
    print(f"  latency p50 {percentile(latencies, 50):.3f} s, p99 {percentile(latencies, 99):.3f} s")
    print(f"server RSS: {before:.0f} MiB before, {after:.0f} MiB after")


if __name__ == "__main__":
    main()
