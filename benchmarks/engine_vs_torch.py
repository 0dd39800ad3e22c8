"""onnxruntime vs PyTorch eager on the same weights, inputs and thread count, side by side.

    python benchmarks/engine_vs_torch.py [--model model.onnx --checkpoint model.safetensors]

Without a model it exports the official `scannet` layout with deterministic weights (speed does
not depend on the weight values). Each (backend, case) runs in its own process so that peak
memory (max RSS) is its own. Prints median seconds, FPS, the ratio, GFLOP/s, and this CPU's
dense 3x3-conv throughput measured in the same run. Not part of CI.
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CASES = ((480, 640, 2), (480, 640, 6), (480, 640, 10), (256, 320, 2))
ROOT = Path(__file__).resolve().parents[1]
WIDTHS = (14, 12, 9, 6, 8, 9)


def child(
    backend: str,
    model: str,
    checkpoint: str,
    height: int,
    width: int,
    refs: int,
    threads: int,
    repeats: int,
) -> dict:
    """Run in a fresh process: median seconds and peak RSS of one backend on one case."""
    import resource
    import statistics
    import time

    sys.path.insert(0, str(ROOT))
    from model_export.export import random_inputs
    from mvs2d_contract.onnx_io import graph_feed, read_metadata

    inputs = random_inputs(refs, height, width, seed=0)
    if backend == "onnxruntime":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        feed = graph_feed(read_metadata(Path(model)), *inputs)
        run = lambda: session.run(None, feed)  # noqa: E731
        flops = None
    else:
        import torch
        from torch.utils.flop_counter import FlopCounterMode

        torch.set_num_threads(threads)
        net = _torch_model(checkpoint)
        tensors = [torch.from_numpy(x) for x in inputs]

        def run():
            with torch.inference_mode():
                return net(*tensors)

        counter = FlopCounterMode(display=False)
        with counter:
            run()
        flops = counter.get_total_flops()
    run()  # warm-up
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        times.append(time.perf_counter() - started)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "median": statistics.median(times),
        "peak_mib": peak_mib,
        "flops": flops,
    }


def _torch_model(checkpoint: str):
    if checkpoint:
        from model_export import load_checkpoint

        return load_checkpoint(checkpoint)
    sys.path.insert(0, str(ROOT / "tests"))
    from model_export import load_official_checkpoint

    from fixtures import deterministic_official_state_dict

    return load_official_checkpoint(deterministic_official_state_dict("scannet"), "scannet")


def conv_throughput(threads: int) -> float:
    """GFLOP/s of a dense 3x3 conv 256 -> 512 at 120x160 (the depth regressor's), torch fp32."""
    import time

    import torch

    torch.set_num_threads(threads)
    conv = torch.nn.Conv2d(256, 512, 3, padding=1).eval()
    x = torch.randn(1, 256, 120, 160)
    flops = 2 * 256 * 512 * 9 * 120 * 160
    with torch.inference_mode():
        conv(x)
        times = []
        for _ in range(5):
            started = time.perf_counter()
            conv(x)
            times.append(time.perf_counter() - started)
    return flops / sorted(times)[len(times) // 2] / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--model", help="ONNX file (default: export the deterministic scannet model)"
    )
    parser.add_argument("--checkpoint", default="", help="safetensors checkpoint matching --model")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(*json.loads(args.child))))
        return
    with tempfile.TemporaryDirectory() as folder:
        model = args.model
        if model is None:
            model = str(Path(folder) / "scannet.onnx")
            _export_deterministic(model)
        peak_conv = conv_throughput(args.threads)
        print(f"dense 3x3 conv 256->512 @120x160, torch fp32, {args.threads} threads: ", end="")
        print(f"{peak_conv:.0f} GFLOP/s")
        header = ("case", "backend", "median s", "FPS", "GFLOP/s", "peak MiB")
        print(" ".join(f"{h:>{w}}" for h, w in zip(header, WIDTHS, strict=True)))
        fps_by_case = {}
        for height, width, refs in CASES:
            results = {}
            for backend in ("torch", "onnxruntime"):
                spec = [
                    backend,
                    model,
                    args.checkpoint,
                    height,
                    width,
                    refs,
                    args.threads,
                    args.repeats,
                ]
                out = subprocess.run(
                    [sys.executable, __file__, "--child", json.dumps(spec)],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                results[backend] = json.loads(out.stdout.strip().splitlines()[-1])
            flops = results["torch"]["flops"]
            for backend, r in results.items():
                gflops = flops / r["median"] / 1e9
                case = f"{height}x{width} N={refs}"
                row = (case, backend, f"{r['median']:.3f}", f"{1 / r['median']:.2f}")
                row += (f"{gflops:.0f}", f"{r['peak_mib']:.0f}")
                print(" ".join(f"{v:>{w}}" for v, w in zip(row, WIDTHS, strict=True)))
            ratio = results["torch"]["median"] / results["onnxruntime"]["median"]
            fps_by_case[(height, width, refs)] = 1 / results["onnxruntime"]["median"]
            print(
                f"{'':>14} onnxruntime is {ratio:.2f}x the speed of torch eager; "
                f"{flops / 1e9:.0f} GFLOP; onnxruntime reaches "
                f"{flops / results['onnxruntime']['median'] / 1e9 / peak_conv:.0%} of the conv peak"
            )
        base = fps_by_case[(480, 640, 2)]
        for refs in (6, 10):
            ratio = fps_by_case[(480, 640, refs)] / base
            print(f"onnxruntime FPS at N={refs} / FPS at N=2 (480x640): {ratio:.2f}")


def _export_deterministic(path: str) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from model_export.export import export_onnx, model_metadata

    net = _torch_model("")
    export_onnx(net, Path(path), model_metadata(net, "none", "deterministic benchmark weights"))


if __name__ == "__main__":
    main()
