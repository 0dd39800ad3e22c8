"""What the attention's logits layout buys the fast path: one checkpoint exported three ways, then
the same scan on each, side by side.

    python benchmarks/attention_layout.py [--checkpoint C.safetensors] [--frames 16]
        [--rounds 3] [--path openvino/bf16] [--sizes 288x384,480x640]

The exports differ only in how the graph computes the matching logits
(``EpipolarAttention.layout`` and ``hypotheses_per_chunk``): ``all at once`` samples the keys at
every hypothesis in one go at every stage (the graph before the layouts), ``chunks`` does it
``HYPOTHESES_PER_CHUNK`` hypotheses at a time, ``default`` is what the exporter writes (chunks,
and the similarity layout where ``layout_for`` picks it). The weights are the same, and the first
frame's depth maps of each export are compared with the first's (in bf16 the similarity layout's
matrix product rounds differently, by about as much as bf16 changes depth anyway: the exporter's
recorded validation says how much that is on real data). The scan is that of
``benchmarks/reference_cache.py`` (16 frames of 640x480 requests, the nearest frames as
references, the reference-key cache on). Prints the CPU first, then mean seconds per frame (best
of ``--rounds`` rounds, the exports interleaved) and the 6/2-reference FPS ratio.
Not part of CI (this machine is noisy: compare numbers within one run only).
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from execution_paths import cpu_line  # noqa: E402
from reference_cache import frame_query, seconds_per_frame  # noqa: E402

from model_export.attention import HYPOTHESES_PER_CHUNK, EpipolarAttention  # noqa: E402
from model_export.checkpoint import load_checkpoint, read_checkpoint_metadata  # noqa: E402
from model_export.export import export_onnx, model_metadata  # noqa: E402
from mvs2d_contract.onnx_io import parse_sizes  # noqa: E402
from service.engine import DepthEngine, EngineOptions  # noqa: E402

BUNDLED_CHECKPOINT = ROOT / "checkpoints" / "mvs2d_scannet_synthetic.fp16.safetensors"
REFERENCES = (2, 6)
CACHE_MB = 256.0
LAYOUTS = ("all at once", "chunks", "default")


def export_layout(checkpoint: Path, layout: str, out: Path) -> None:
    """``checkpoint`` exported (fp16-stored weights) with the logits laid out as ``layout``."""
    model = load_checkpoint(checkpoint).half().float()
    for module in model.modules():
        if isinstance(module, EpipolarAttention) and layout != "default":
            module.layout = "sampled"
            chunk = HYPOTHESES_PER_CHUNK if layout == "chunks" else model.config.num_hypotheses
            module.hypotheses_per_chunk = chunk
    provenance = read_checkpoint_metadata(checkpoint)
    metadata = model_metadata(model, provenance.get("training_data", "unknown"), "benchmark")
    export_onnx(model, out, metadata, fp16_weights=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", type=Path, default=BUNDLED_CHECKPOINT)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3, help="scans per setting; best kept")
    parser.add_argument("--path", default="openvino/bf16", help="provider/precision")
    parser.add_argument("--sizes", default="288x384,480x640", help="working resolutions HxW,...")
    args = parser.parse_args()
    provider, precision = args.path.split("/")
    sizes = parse_sizes(args.sizes)
    print(cpu_line())
    with tempfile.TemporaryDirectory() as folder:
        engines = {}
        for layout in LAYOUTS:
            path = Path(folder) / f"{layout.replace(' ', '_')}.onnx"
            export_layout(args.checkpoint, layout, path)
            engines[layout] = DepthEngine(
                path, EngineOptions(provider=provider, precision=precision)
            )
        first = {size: frame_query(3, 1, 2, size) for size in sizes}
        for layout, engine in engines.items():
            for size in sizes:  # compiles each size, untimed; and the outputs compared
                depth = engine.estimate(first[size]).depth
                baseline = engines[LAYOUTS[0]].estimate(first[size]).depth
                change = np.abs(depth - baseline) / baseline
                print(
                    f"{layout}, {size[0]}x{size[1]}: |depth - {LAYOUTS[0]}'s| / depth: "
                    f"mean {change.mean():.1e}, max {change.max():.1e}"
                )
        best: dict[tuple[str, tuple[int, int], int], float] = {}
        for _ in range(args.rounds):
            for size in sizes:
                for refs in REFERENCES:
                    for layout, engine in engines.items():
                        seconds = seconds_per_frame(engine, CACHE_MB, args.frames, refs, size)
                        key = (layout, size, refs)
                        best[key] = min(best.get(key, np.inf), seconds["total"])
    print(
        f"\n## a {args.frames}-frame scan of 640x480 requests on {args.path}, 2 threads, "
        f"reference-key cache on: mean seconds per frame, best of {args.rounds} rounds"
    )
    print(f"| layout | working size | 2 refs | 6 refs | 6/2-ref FPS | vs {LAYOUTS[0]}, 6 refs |")
    print("| --- | --- | --- | --- | --- | --- |")
    for size in sizes:
        for layout in LAYOUTS:
            few, many = (best[layout, size, refs] for refs in REFERENCES)
            speed_up = best[LAYOUTS[0], size, REFERENCES[1]] / many
            print(
                f"| {layout} | {size[0]}x{size[1]} | {few:.3f} | {many:.3f} | {few / many:.2f} | "
                f"{speed_up:.2f}x |"
            )


if __name__ == "__main__":
    main()
