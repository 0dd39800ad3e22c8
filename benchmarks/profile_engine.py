"""Where onnxruntime spends its time: per-op-type totals from its profiler, plus the session
options (optimisation level, execution mode) measured side by side.

    python benchmarks/profile_engine.py [--model model.onnx] [--size 480 640] [--refs 2]
"""

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from engine_vs_torch import _export_deterministic  # noqa: E402

from model_export.export import random_inputs  # noqa: E402
from mvs2d_contract.onnx_io import graph_feed, read_metadata  # noqa: E402


def session(
    model: str, threads: int, level: str = "all", mode: str = "sequential", profile: bool = False
):
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1 if mode == "sequential" else threads
    options.graph_optimization_level = {
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[level]
    options.execution_mode = {
        "sequential": ort.ExecutionMode.ORT_SEQUENTIAL,
        "parallel": ort.ExecutionMode.ORT_PARALLEL,
    }[mode]
    options.enable_profiling = profile
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def median_seconds(s: ort.InferenceSession, feed: dict, repeats: int) -> float:
    s.run(None, feed)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        s.run(None, feed)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640))
    parser.add_argument("--refs", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        model = args.model or str(Path(folder) / "m.onnx")
        if not args.model:
            _export_deterministic(model)
        metadata = read_metadata(Path(model))
        feed = graph_feed(metadata, *random_inputs(args.refs, *args.size, seed=0))
        height, width = args.size
        print(f"session options at {height}x{width} N={args.refs}, {args.threads} threads:")
        base = None
        for level, mode in (
            ("all", "sequential"),
            ("extended", "sequential"),
            ("basic", "sequential"),
            ("all", "parallel"),
        ):
            seconds = median_seconds(session(model, args.threads, level, mode), feed, args.repeats)
            base = base or seconds
            print(f"  {level:>8} {mode:>10}: {seconds:.3f} s ({base / seconds:.2f}x of the first)")
        profiled = session(model, args.threads, profile=True)
        for _ in range(args.repeats):
            profiled.run(None, feed)
        trace = json.loads(Path(profiled.end_profiling()).read_text())
        by_op, by_node = defaultdict(float), defaultdict(float)
        for event in trace:
            if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
                by_op[event["args"]["op_name"]] += event["dur"] / 1e6 / args.repeats
                by_node[event["name"][: -len("_kernel_time")]] += event["dur"] / 1e6 / args.repeats
        total = sum(by_op.values())
        print(f"per op type (seconds per run, {total:.3f} s of kernels):")
        for op, seconds in sorted(by_op.items(), key=lambda kv: -kv[1])[:10]:
            print(f"  {op:>24} {seconds:.3f} ({seconds / total:.0%})")
        print("slowest nodes:")
        for node, seconds in sorted(by_node.items(), key=lambda kv: -kv[1])[:8]:
            print(f"  {node[:60]:>60} {seconds:.3f} ({seconds / total:.0%})")


if __name__ == "__main__":
    main()
