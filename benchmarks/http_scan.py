"""A scan through the HTTP server: the 6/2-reference ratio as a client sees it, and where each
extra reference goes on the server.

    python benchmarks/http_scan.py [--model M.onnx] [--frames 16] [--rounds 3] [--size 480 640]

Starts ``mvs2d-serve`` on 127.0.0.1 (the reference-key cache on, as by default) and sends a scan
of ``--frames`` distinct 640x480 images (the sample room's first view, each with its own faint
noise, encoded as JPEG and then as PNG; cameras 5 cm apart on a line) in order, each frame with
its nearest 2 and then 6 frames as references (``benchmarks/reference_cache.py``'s choice) at
working resolution ``--size``. Prints the CPU, then per format: mean seconds per frame over the
scan (its first frame left out: nothing is cached yet), best of ``--rounds``, the 6/2-reference
FPS ratio, and what one more reference adds to each stage of the server's ``Server-Timing``.
Not part of CI (this machine is noisy: compare numbers within one run only).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from execution_paths import cpu_line  # noqa: E402
from live_server import running_server  # noqa: E402
from reference_cache import REFERENCES, neighbours  # noqa: E402

from mvs2d_client.client import build_depth_request  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

SAMPLE_VIEW = ROOT / "examples" / "room" / "rgb" / "000000.jpg"
FORMATS = (".jpg", ".png")


def scan_frames(frames: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """``frames`` 640x480 BGR images that differ from each other, one K [3, 3] and
    world-to-camera poses [F, 4, 4]."""
    rng = np.random.default_rng(0)
    view = cv2.resize(cv2.imread(str(SAMPLE_VIEW)), (640, 480)).astype(np.int16)
    images = [
        np.clip(view + rng.integers(-3, 4, view.shape), 0, 255).astype(np.uint8)
        for _ in range(frames)
    ]
    k = np.array([[576.0, 0, 320], [0, 576.0, 240], [0, 0, 1]])
    poses = np.repeat(np.eye(4)[None], frames, 0)
    poses[:, 0, 3] = -0.05 * np.arange(frames)
    return images, k, poses


def server_stages(response: httpx.Response) -> dict[str, float]:
    """The ``Server-Timing`` header as stage -> milliseconds."""
    stages = {}
    for entry in response.headers["Server-Timing"].split(", "):
        name, duration = entry.split(";dur=")
        stages[name] = float(duration)
    return stages


def one_scan(
    client: httpx.Client, data: list[bytes], k: np.ndarray, poses: np.ndarray, refs: int, size
) -> tuple[float, dict[str, float]]:
    """Mean seconds per frame and mean server milliseconds per stage, the first frame left out."""
    seconds, stages = [], {}
    for index in range(len(data)):
        chosen = neighbours(index, len(data), refs)
        request = build_depth_request(
            data[index],
            [data[i] for i in chosen],
            k,
            poses[[index, *chosen]],
            "world_to_camera",
            "opencv",
            1.0,
            size,
        )
        started = time.perf_counter()
        response = client.post("/depth", **request)
        elapsed = time.perf_counter() - started
        response.raise_for_status()
        if index:
            seconds.append(elapsed)
            for name, ms in server_stages(response).items():
                stages.setdefault(name, []).append(ms)
    return statistics.mean(seconds), {name: statistics.mean(v) for name, v in stages.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3, help="scans per setting; best kept")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    args = parser.parse_args()
    size = tuple(args.size)
    print(cpu_line())
    images, k, poses = scan_frames(args.frames)
    with running_server(args.model) as (url, _):
        client = httpx.Client(base_url=url, timeout=120)
        for extension in FORMATS:
            data = [cv2.imencode(extension, image)[1].tobytes() for image in images]
            best: dict[int, tuple[float, dict[str, float]]] = {}
            for _ in range(args.rounds):
                for refs in REFERENCES:
                    measured = one_scan(client, data, k, poses, refs, size)
                    if refs not in best or measured[0] < best[refs][0]:
                        best[refs] = measured
            (few, few_stages), (many, many_stages) = best[REFERENCES[0]], best[REFERENCES[1]]
            extra = REFERENCES[1] - REFERENCES[0]
            print(
                f"\n## {extension[1:].upper()} frames ({statistics.mean(map(len, data)) / 1e3:.0f} kB), "
                f"working resolution {size[0]}x{size[1]}, best of {args.rounds}: "
                f"{REFERENCES[0]} refs {few:.3f} s/frame, {REFERENCES[1]} refs {many:.3f} s/frame, "
                f"6/2-ref FPS {few / many:.2f}"
            )
            print("| per extra reference, ms | " + " | ".join(few_stages) + " | client |")
            print("| --- " * (len(few_stages) + 2) + "|")
            costs = [(many_stages[n] - few_stages[n]) / extra for n in few_stages]
            print(
                "| | "
                + " | ".join(f"{c:.1f}" for c in costs)
                + f" | {(many - few) / extra * 1e3:.1f} |"
            )


if __name__ == "__main__":
    main()
