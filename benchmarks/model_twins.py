"""The bundled model against its twins (other exports of the same checkpoint: the slim reference
trunk, low-rank matching), side by side in one run: speed with 2 and 6 references (and the
6/2-reference FPS ratio), what one more reference costs per engine stage, and AbsRel on the
synthetic test split and, where present, the real ScanNet frames.

    mvs2d-export --checkpoint checkpoints/mvs2d_scannet_synthetic.fp16.safetensors \\
        --reference-trunk checkpoints/mvs2d_scannet_synthetic.slim_references.fp16.safetensors \\
        --fp16-weights --validation-scenes 4 --working-resolutions 288x384 --out runs/slim.onnx
    mvs2d-export --checkpoint checkpoints/mvs2d_scannet_synthetic.fp16.safetensors \\
        --matching-ranks 16,8,4 \\
        --fp16-weights --validation-scenes 4 --working-resolutions 288x384 --out runs/fold.onnx
    python benchmarks/model_twins.py --twin slim=runs/slim.onnx --twin fold=runs/fold.onnx \\
        [--path auto/auto] [--repeats 7]

Speed is ``DepthEngine.estimate`` on a 640x480 request with the reference cache off (every
reference runs its trunk, as in a fresh request), at the bundled model's default working size
and at 480x640; the models and both reference counts take turns within each repeat, so their
ratios are measured side by side. ``head``: the split graph's head alone, keys given, fastest calls,
so what one more reference adds there is not lost in the rest of a request's noise. Prints the CPU first.
Not part of CI (minutes; this machine is noisy: compare numbers within one run only).
"""

import argparse
import statistics
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks"), str(ROOT / "tests")]

from execution_paths import cpu_line  # noqa: E402

from model_export.evaluation import (  # noqa: E402
    evaluate,
    onnx_predictor,
    scannet_folder,
    synthetic_test_split,
)
from model_export.export import random_inputs  # noqa: E402
from model_export.validation import HIGH_RESOLUTION, VALIDATION_FRAMES  # noqa: E402
from model_export.working_resolution import latency_request  # noqa: E402
from mvs2d_contract.onnx_io import graph_feed, read_metadata  # noqa: E402
from mvs2d_contract.runtime import choose_path  # noqa: E402
from service.engine import DepthEngine, EngineOptions  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

from fixtures import SHARED  # noqa: E402

REFERENCES = (2, 6)
STAGES = ("preprocess", "geometry", "reference_keys", "inference")


def speed(models: dict[str, Path], path: str, repeats: int) -> None:
    """Median seconds per request; per extra reference, each stage's share."""
    provider, precision = path.split("/")
    options = EngineOptions(provider=provider, precision=precision, reference_cache_mb=0)
    engines = {name: DepthEngine(model, options) for name, model in models.items()}
    print("\n## speed: a 640x480 request, reference cache off, medians")
    for name, engine in engines.items():
        print(f"- {name}: {engine.path_name}")
    default = read_metadata(models["bundled"]).default_resolution
    print("| model | working size | refs | seconds | FPS | 6/2-ref FPS | vs bundled |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    costs = []
    for size in sorted({tuple(default), HIGH_RESOLUTION}):
        runs = [
            (name, refs, replace(latency_request(refs), working_resolution=size))
            for name in engines
            for refs in REFERENCES
        ]
        for name, _, query in runs:
            engines[name].estimate(query)
        totals = {(name, refs): [] for name, refs, _ in runs}
        stages = {(name, refs): {s: [] for s in STAGES} for name, refs, _ in runs}
        for _ in range(repeats):
            for name, refs, query in runs:
                started = time.perf_counter()
                maps = engines[name].estimate(query)
                totals[(name, refs)].append(time.perf_counter() - started)
                for stage in STAGES:
                    stages[(name, refs)][stage].append(maps.timings.get(stage, 0.0))
        median = {key: statistics.median(times) for key, times in totals.items()}
        for name, refs, _ in runs:
            seconds = median[(name, refs)]
            growth = median[(name, REFERENCES[0])] / seconds
            versus = median[("bundled", refs)] / seconds
            print(
                f"| {name} | {size[0]}x{size[1]} | {refs} | {seconds:.3f} | {1 / seconds:.2f} "
                f"| {growth:.2f} | {versus:.2f}x |"
            )
        for name in engines:
            extra = [
                (
                    statistics.median(stages[(name, REFERENCES[1])][s])
                    - statistics.median(stages[(name, REFERENCES[0])][s])
                )
                / (REFERENCES[1] - REFERENCES[0])
                for s in STAGES
            ]
            costs.append((name, size, extra))
    print(
        "\nper extra reference, ms (median of the 6-reference request minus the 2-reference one, / 4):"
    )
    print(f"| model | working size | {' | '.join(STAGES)} |")
    print(f"| --- | --- | {' | '.join('---' for _ in STAGES)} |")
    for name, size, extra in costs:
        cells = " | ".join(f"{v * 1000:.1f}" for v in extra)
        print(f"| {name} | {size[0]}x{size[1]} | {cells} |")


def head(models: dict[str, Path], path: str, repeats: int) -> None:
    """The head alone (the split graph's second part: source encoder, attention, decoder) on
    random scenes whose keys are given: the fastest of ``repeats`` calls with 2 and 6 references
    (a call's own cost, which the host's other load only adds to: a reference adds a few ms to a
    head of hundreds, less than medians move here), the models and counts taking turns, and what
    one more reference adds to it."""
    provider, precision = path.split("/")
    options = EngineOptions(provider=provider, precision=precision, reference_cache_mb=0)
    engines = {name: DepthEngine(model, options) for name, model in models.items()}
    print("\n## the head alone: keys given, fastest calls")
    print("| model | working size | 2 refs ms | 6 refs ms | per extra reference ms |")
    print("| --- | --- | --- | --- | --- |")
    default = read_metadata(models["bundled"]).default_resolution
    for size in sorted({tuple(default), HIGH_RESOLUTION}):
        runs = []
        for name, engine in engines.items():
            for refs in REFERENCES:
                feed = graph_feed(engine.metadata, *random_inputs(refs, *size, seed=refs))
                feed |= engine.sessions.reference_keys(feed.pop("references"))
                runs.append((name, refs, engine, feed))
        times = {(name, refs): [] for name, refs, _, _ in runs}
        for round_ in range(repeats + 1):  # the first round warms up
            for name, refs, engine, feed in runs:
                started = time.perf_counter()
                engine.sessions.head.run(["depth"], feed)
                if round_:
                    times[(name, refs)].append(time.perf_counter() - started)
        for name in engines:
            two, six = (min(times[(name, refs)]) * 1000 for refs in REFERENCES)
            extra = (six - two) / (REFERENCES[1] - REFERENCES[0])
            print(f"| {name} | {size[0]}x{size[1]} | {two:.1f} | {six:.1f} | {extra:.2f} |")


def accuracy(models: dict[str, Path], path: str, scenes: int) -> None:
    """AbsRel of every model, each on the path ``path`` resolves to for it (``auto`` takes a
    reduced precision only where the model records its validation), at the default size and
    480x640."""
    metadata = read_metadata(models["bundled"])
    depth_range = (metadata.min_depth, metadata.max_depth)
    frames = SHARED / "fixtures" / "scannet_scene0708_00"
    print("\n## accuracy: AbsRel (change vs bundled)")
    predictors = {}
    for name, model in models.items():
        chosen = choose_path(read_metadata(model), *path.split("/")).path
        print(f"- {name}: {chosen}")
        predictors[name] = onnx_predictor(model, chosen, threads=2)[0]
    twins = [name for name in models if name != "bundled"]
    print(f"| data | working size | bundled | {' | '.join(twins)} |")
    print(f"| --- | --- | --- | {' | '.join('---' for _ in twins)} |")
    for size in sorted({tuple(metadata.default_resolution), HIGH_RESOLUTION}):
        data = {f"synthetic test split ({scenes})": partial(synthetic_test_split, scenes, size)}
        if frames.is_dir():
            source, *references = VALIDATION_FRAMES
            data["ScanNet frames"] = partial(scannet_folder, frames, source, references)
        for label, samples in data.items():
            absrel = {
                name: evaluate(predict, samples(), size, depth_range)["abs_rel"]
                for name, predict in predictors.items()
            }
            base = absrel["bundled"]
            cells = " | ".join(
                f"{absrel[name]:.4f} ({(absrel[name] - base) / base:+.1%})" for name in twins
            )
            print(f"| {label} | {size[0]}x{size[1]} | {base:.4f} | {cells} |")


def _twin(text: str) -> tuple[str, Path]:
    name, _, model = text.partition("=")
    if not name or not model or name == "bundled":
        raise argparse.ArgumentTypeError(f"expected NAME=MODEL (NAME not 'bundled'), got {text!r}")
    return name, Path(model)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    parser.add_argument(
        "--twin",
        type=_twin,
        action="append",
        required=True,
        metavar="NAME=MODEL",
        help="another export of the bundled checkpoint (repeatable)",
    )
    parser.add_argument("--path", default="auto/auto", help="provider/precision (default auto)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--scenes", type=int, default=24, help="synthetic test scenes")
    parser.add_argument(
        "--parts", default="speed,head,accuracy", help="comma-separated: speed, head, accuracy"
    )
    args = parser.parse_args()
    print(cpu_line())
    models = {"bundled": args.model, **dict(args.twin)}
    parts = set(args.parts.split(","))
    unknown = parts - {"speed", "head", "accuracy"}
    if unknown:
        parser.error(f"--parts: unknown {sorted(unknown)}")
    if "speed" in parts:
        speed(models, args.path, args.repeats)
    if "head" in parts:
        head(models, args.path, 2 * args.repeats)
    if "accuracy" in parts:
        accuracy(models, args.path, args.scenes)


if __name__ == "__main__":
    main()
