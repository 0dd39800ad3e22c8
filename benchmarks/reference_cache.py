"""What the reference-key cache buys a scan: frames sent in order, each with its nearest frames as
references, with the cache on and off, side by side in one run.

    python benchmarks/reference_cache.py [--model M.onnx] [--frames 16] [--rounds 3] [--path auto]

Each frame is a 640x480 request (distinct random images, cameras 5 cm apart on a line) whose
references are the frames nearest in order (i-1, i+1, i-2, ...; at the ends, the next nearest).
With the cache, a frame costs its source, the attention over its references and the keys of the
one reference not seen before; without it, every reference runs the feature extractor. Prints
the CPU first; seconds are the mean per frame over the whole sequence (cold cache at its start);
then what one more reference adds to each engine stage.
Not part of CI (this machine is noisy: compare numbers within one run only).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from execution_paths import cpu_line  # noqa: E402

from model_export.validation import HIGH_RESOLUTION  # noqa: E402
from service.engine import DepthEngine, DepthQuery, EngineOptions  # noqa: E402
from service.reference_cache import ReferenceKeyCache  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

REFERENCES = (2, 6)
CACHE_MB = (0.0, 256.0)


def scan(frames: int, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """``frames`` 640x480 RGB uint8 images (what the server decodes a PNG or JPEG to), one K
    [3, 3] and world-to-camera poses [F, 4, 4]."""
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(frames)]
    k = np.array([[576.0, 0, 320], [0, 576.0, 240], [0, 0, 1]])
    poses = np.repeat(np.eye(4)[None], frames, 0)
    poses[:, 0, 3] = -0.05 * np.arange(frames)
    return images, k, poses


def neighbours(index: int, frames: int, count: int) -> list[int]:
    """The ``count`` frames nearest ``index`` in order, nearer first (before after, at a tie)."""
    others = sorted((i for i in range(frames) if i != index), key=lambda i: (abs(i - index), i))
    return others[:count]


def frame_query(frames: int, index: int, refs: int, size: tuple[int, int]) -> DepthQuery:
    """Frame ``index`` of a ``frames``-frame scan with its ``refs`` nearest frames."""
    images, k, poses = scan(frames)
    chosen = neighbours(index, frames, refs)
    return DepthQuery(
        images[index],
        [images[i] for i in chosen],
        k,
        poses[[index, *chosen]],
        "world_to_camera",
        working_resolution=size,
    )


def seconds_per_frame(
    engine: DepthEngine, cache_mb: float, frames: int, refs: int, size: tuple[int, int]
) -> dict[str, float]:
    """Mean seconds per frame over one scan, with an empty cache of ``cache_mb`` at its start:
    ``total`` (``engine.estimate``) and each of the engine's stages."""
    queries = [frame_query(frames, index, refs, size) for index in range(frames)]
    engine.reference_cache = ReferenceKeyCache(int(cache_mb * 2**20))
    times: dict[str, list[float]] = {}
    for query in queries:
        started = time.perf_counter()
        maps = engine.estimate(query)
        for stage, seconds in (maps.timings | {"total": time.perf_counter() - started}).items():
            times.setdefault(stage, []).append(seconds)
    return {stage: statistics.mean(values) for stage, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3, help="scans per setting; best kept")
    parser.add_argument("--path", default="auto", help="provider/precision, or auto")
    args = parser.parse_args()
    provider, precision = ("auto", "auto") if args.path == "auto" else args.path.split("/")
    print(cpu_line())
    engine = DepthEngine(args.model, EngineOptions(provider=provider, precision=precision))
    print(
        f"\n## a {args.frames}-frame scan of 640x480 requests on {engine.path_name}, 2 threads: "
        f"mean seconds per frame, best of {args.rounds} rounds (settings interleaved, one engine)"
    )
    print("| working size | refs | cache | s/frame | FPS | 6/2-ref FPS | cache speed-up |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    stages: dict[tuple[int, int], dict] = {}
    for size in (engine.metadata.default_resolution, HIGH_RESOLUTION):
        engine.estimate(frame_query(3, 1, 2, size))  # compiles this size, untimed
        best: dict[tuple[int, float], dict[str, float]] = {}
        for _ in range(args.rounds):
            for refs in REFERENCES:
                for cache_mb in CACHE_MB:
                    measured = seconds_per_frame(engine, cache_mb, args.frames, refs, size)
                    kept = best.get((refs, cache_mb))
                    if kept is None or measured["total"] < kept["total"]:
                        best[refs, cache_mb] = measured
        stages[size] = best
        for cache_mb in CACHE_MB:
            for refs in REFERENCES:
                seconds = best[refs, cache_mb]["total"]
                print(
                    f"| {size[0]}x{size[1]} | {refs} | {'on' if cache_mb else 'off'} | "
                    f"{seconds:.3f} | {1 / seconds:.2f} | "
                    f"{best[REFERENCES[0], cache_mb]['total'] / seconds:.2f} | "
                    f"{best[refs, CACHE_MB[0]]['total'] / seconds:.2f}x |"
                )
    print_extra_reference_cost(stages)


def print_extra_reference_cost(stages: dict) -> None:
    """Milliseconds one more reference adds to each stage, from the 2- and 6-reference scans."""
    extra = REFERENCES[1] - REFERENCES[0]
    names = ("preprocess", "geometry", "reference_keys", "inference", "total")
    print(f"\n## what one more reference costs, ms per frame (from {REFERENCES} references)")
    print("| working size | cache | " + " | ".join(names) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in names) + " |")
    for size, best in stages.items():
        for cache_mb in CACHE_MB:
            few, many = best[REFERENCES[0], cache_mb], best[REFERENCES[1], cache_mb]
            costs = [(many[n] - few[n]) / extra * 1000 for n in names]
            print(
                f"| {size[0]}x{size[1]} | {'on' if cache_mb else 'off'} | "
                + " | ".join(f"{c:.1f}" for c in costs)
                + " |"
            )


if __name__ == "__main__":
    main()
