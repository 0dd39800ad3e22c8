"""Every execution path side by side: speed by resolution and view count, accuracy, cold start.

    python benchmarks/execution_paths.py [--model M.onnx] [--int8 M.int8.onnx] [--repeats 5]
        [--parts speed,accuracy,cold-start]

Paths: cpu/fp32, openvino/fp32, openvino/bf16 (where the CPU has native bf16), and with
``--int8`` cpu/int8 and openvino/int8; plus PyTorch eager fp32 on the bundled checkpoint. Speed
is ``DepthEngine.estimate`` on a 640x480 request (resizing, float64 grids, inference, resizing
back) at working resolutions 192x256, the model's default and 480x640 with 2 and 6 references
(the two taking turns, so that their ratio is measured side by side); ratios are against
cpu/fp32 in this run. Accuracy: AbsRel of each path on the synthetic test
split and, where present, on real ScanNet frames (``$MVS2D_SHARED``). Cold start:
``mvs2d-serve`` (auto) to /readyz, with an empty and with a warm OpenVINO cache. Prints the CPU,
its bf16 flags and what runs OpenVINO first.
Not part of CI (minutes; this machine is noisy: compare numbers within one run only).
"""

import argparse
import gc
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from live_server import running_server  # noqa: E402

from model_export.evaluation import (  # noqa: E402
    evaluate,
    onnx_predictor,
    synthetic_test_split,
)
from model_export.export import random_inputs  # noqa: E402
from model_export.validation import HIGH_RESOLUTION, cpu_model, validation_data  # noqa: E402
from model_export.working_resolution import latency_request  # noqa: E402
from mvs2d_contract.onnx_io import read_metadata  # noqa: E402
from mvs2d_contract.runtime import (  # noqa: E402
    ExecutionPath,
    openvino_backend,
    unavailable_reason,
)
from service.engine import DepthEngine, DepthQuery, EngineOptions  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

from fixtures import SHARED  # noqa: E402

CHECKPOINT = ROOT / "checkpoints" / "mvs2d_scannet_synthetic.fp16.safetensors"
SIZES = ((192, 256), HIGH_RESOLUTION)
"""Working resolutions timed, besides the model's recorded default."""
REFERENCES = (2, 6)
FLOAT_PATHS = ("cpu/fp32", "openvino/fp32", "openvino/bf16")
INT8_PATHS = ("cpu/int8", "openvino/int8")


def cpu_line() -> str:
    text = Path("/proc/cpuinfo").read_text()
    flags = [f for f in ("amx_bf16", "avx512_bf16") if f" {f}" in text] or ["neither"]
    backend, reason = openvino_backend()
    openvino = (
        f"OpenVINO through {backend.name}, capabilities: {' '.join(backend.capabilities)}"
        if backend
        else f"no OpenVINO ({reason})"
    )
    return f"CPU: {cpu_model()}; bf16 flags: {', '.join(flags)}; {openvino}"


def median_estimates(
    runs: list[tuple[DepthEngine, DepthQuery]], repeats: int
) -> list[tuple[float, float]]:
    """Per (engine, query): the median seconds of one request end to end and of its float64
    grid building. The runs take turns, so that the machine's drift hits each alike and their
    ratios are measured side by side."""
    for engine, query in runs:
        engine.estimate(query)
    totals: list[list[float]] = [[] for _ in runs]
    geometry: list[list[float]] = [[] for _ in runs]
    for _ in range(repeats):
        for index, (engine, query) in enumerate(runs):
            started = time.perf_counter()
            maps = engine.estimate(query)
            totals[index].append(time.perf_counter() - started)
            geometry[index].append(maps.timings["geometry"])
    return [
        (statistics.median(t), statistics.median(g)) for t, g in zip(totals, geometry, strict=True)
    ]


def torch_seconds(size: tuple[int, int], refs: int, repeats: int) -> float | None:
    try:
        import torch

        from model_export import load_checkpoint
    except ImportError:
        return None
    torch.set_num_threads(2)
    model = load_checkpoint(CHECKPOINT).eval()
    inputs = [torch.from_numpy(x) for x in random_inputs(refs, *size, seed=refs)]
    times = []
    with torch.inference_mode():
        model(*inputs)
        for _ in range(repeats):
            started = time.perf_counter()
            model(*inputs)
            times.append(time.perf_counter() - started)
    return statistics.median(times)


def speed(models: dict[str, Path], repeats: int) -> None:
    print("\n## speed: a 640x480 request, 2 threads, median seconds")
    print("| path | working size | refs | seconds | FPS | vs cpu/fp32 | grids ms | 6/2-ref FPS |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    baseline, two_refs = {}, {}
    default = read_metadata(models["cpu/fp32"]).default_resolution
    sizes = sorted({*SIZES, tuple(default)})
    for name, model in models.items():
        provider, precision = name.split("/")
        # No reference reused: each repeat computes its references, as a fresh request does.
        options = EngineOptions(provider=provider, precision=precision, reference_cache_mb=0)
        engine = DepthEngine(model, options)
        for size in sizes:
            runs = [
                (engine, replace(latency_request(refs), working_resolution=size))
                for refs in REFERENCES
            ]
            timed = median_estimates(runs, repeats)
            for refs, (seconds, grids) in zip(REFERENCES, timed, strict=True):
                baseline.setdefault((size, refs), seconds)
                ratio = baseline[(size, refs)] / seconds
                two_refs.setdefault((name, size), seconds)
                growth = two_refs[(name, size)] / seconds if refs != REFERENCES[0] else 1.0
                print(
                    f"| {name} | {size[0]}x{size[1]} | {refs} | {seconds:.3f} | {1 / seconds:.2f} "
                    f"| {ratio:.2f}x | {grids * 1000:.1f} | {growth:.2f} |"
                )
        del engine  # an idle OpenVINO session's threads would slow the next path down
        gc.collect()
    for size in sizes:
        seconds = torch_seconds(size, 2, repeats)
        if seconds is not None:
            print(
                f"| torch eager fp32 (network only) | {size[0]}x{size[1]} | 2 | {seconds:.3f} "
                f"| {1 / seconds:.2f} | {baseline[(size, 2)] / seconds:.2f}x | - | - |"
            )


def accuracy(models: dict[str, Path], scenes: int) -> None:
    print("\n## accuracy: AbsRel per path (change vs cpu/fp32 of the float model)")
    print("| path | data | AbsRel | change |")
    print("| --- | --- | --- | --- |")
    metadata = read_metadata(models["cpu/fp32"])
    depth_range = (metadata.min_depth, metadata.max_depth)
    frames = SHARED / "fixtures" / "scannet_scene0708_00"
    data = validation_data(
        metadata,
        scenes,
        [frames] if frames.is_dir() else [],
        rendered=synthetic_test_split,
        label="synthetic test split",
    )
    fp32 = {}
    for name, model in models.items():
        predict, _ = onnx_predictor(model, ExecutionPath(*name.split("/")), threads=2)
        for label, (size, samples) in data.items():
            absrel = evaluate(predict, samples(), size, depth_range)["abs_rel"]
            base = fp32.setdefault(label, absrel)
            print(f"| {name} | {label} | {absrel:.4f} | {(absrel - base) / base:+.2%} |")
        del predict
        gc.collect()


def cold_start(model: Path) -> None:
    print("\n## cold start: mvs2d-serve (auto) to /readyz, 2 threads")
    with tempfile.TemporaryDirectory() as cache:
        for label in ("empty cache", "warm cache"):
            started = time.perf_counter()
            with running_server(model, cache_dir=cache) as (url, _):
                ready = time.perf_counter() - started
                path = httpx.get(f"{url}/v1/model").json()["execution"]["path"]
            print(f"- {label}: {ready:.1f} s ({path})")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    parser.add_argument("--int8", type=Path, help="an int8 twin of --model")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scenes", type=int, default=8, help="synthetic test scenes")
    parser.add_argument(
        "--parts",
        default="speed,accuracy,cold-start",
        help="comma-separated: which of speed, accuracy, cold-start to run (default all)",
    )
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    unknown = parts - {"speed", "accuracy", "cold-start"}
    if unknown:
        parser.error(f"--parts: unknown {sorted(unknown)}")
    print(cpu_line())
    models = {}
    for name in FLOAT_PATHS + (INT8_PATHS if args.int8 else ()):
        path = ExecutionPath(*name.split("/"))
        model = args.int8 if path.precision == "int8" else args.model
        reason = unavailable_reason(path, read_metadata(model))
        if reason:
            print(f"- {name}: skipped ({reason})")
            continue
        models[name] = model
    if "speed" in parts:
        speed(models, args.repeats)
    if "accuracy" in parts:
        accuracy(models, args.scenes)
    if "cold-start" in parts:
        cold_start(args.model)


if __name__ == "__main__":
    main()
