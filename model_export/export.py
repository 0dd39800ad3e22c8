"""``mvs2d-export``: trace the network to ONNX under the contract in ``mvs2d_contract.onnx_io``.

The graph has B, N, H and W dynamic (H, W multiples of 32), GridSample on 4-D tensors only,
opset 17, and takes the epipolar sampling grids as inputs (``mvs2d_contract.sampling``). The
export verifies itself: ``onnx.checker``, then onnxruntime against PyTorch on random scenes at
N = 1, 2, 5 and two resolutions; past the tolerance it fails loudly. Then it measures the
reduced-precision paths and records them in the file (``model_export.validation``).
"""

import argparse
import copy
import sys
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from model_export.arguments import output_file
from model_export.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_metadata
from model_export.config import RELEASE_VARIANTS
from model_export.evaluation import scannet_folder_problem, scene_count
from model_export.mvs2d import MVS2D
from model_export.official import load_official_checkpoint
from model_export.resnet import STAGE_STRIDES
from mvs2d_contract.onnx_io import (
    DEPTH_UNITS,
    ModelMetadata,
    graph_feed,
    input_ranks,
    map_outputs,
    matching_logits_name,
    output_names,
    parse_sizes,
    reference_keys_name,
    sampling_names,
)

OPSET = 17
VERIFY_CASES: tuple[tuple[int, int, int], ...] = (
    (1, 96, 128),
    (2, 96, 128),
    (5, 64, 160),
    (2, 128, 96),
)
"""(references, height, width) of the self-check scenes."""
VERIFY_TOLERANCE = 1e-3
"""Max |onnxruntime - torch| allowed for every output but confidence, relative to its scale: the
depth range for depth and uncertainty, the largest |value| for matching logits and reference keys."""
CONFIDENCE_TOLERANCE = 1e-3
CONFIDENCE_OUTLIERS = 0.01
"""Confidence may differ by more than CONFIDENCE_TOLERANCE on at most this fraction of pixels.

Confidence is the mass within +-``confidence_window`` anchors of the expected anchor: where that
expectation sits on a window edge, a 1e-6 difference in it moves the window by one anchor and the
confidence by the mass of that anchor. Those pixels are few; a wrong graph changes most pixels.
"""


class _Exported(nn.Module):
    """The network with the contract's positional outputs."""

    def __init__(self, model: MVS2D) -> None:
        super().__init__()
        self.model = model

    def forward(self, source: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``inputs``: the references, then the sampling grids and masks (none for ``mono``)."""
        references, sampling = (inputs[0], list(inputs[1:])) if inputs else (None, [])
        # The references apart from the source, so that the graph splits at their keys.
        out = self.model.forward_keyed(source, self.model.reference_keys(references), sampling)
        return tuple(
            out[name]
            for name in output_names(
                self.model.config.confidence_head, self.model.config.attention_layers
            )
        )


def model_metadata(model: MVS2D, training_data: str, weights: str) -> ModelMetadata:
    """What the exported file says about ``model`` (no validation recorded yet)."""
    c = model.config
    return ModelMetadata(
        variant=c.variant,
        attention_layers=c.attention_layers,
        min_depth=c.min_depth,
        max_depth=c.max_depth,
        depth_unit=c.depth_unit,
        num_hypotheses=c.num_hypotheses,
        trained_views=c.trained_views,
        training_resolution=c.training_resolution,
        training_data=training_data,
        weights=weights,
        outputs=output_names(c.confidence_head, c.attention_layers),
        attention_strides=tuple(STAGE_STRIDES[name] for name in c.attention_layers),
        hypotheses=tuple(float(v) for v in model.depth_hypotheses.float()),
        sampling_offsets=tuple(c.sampling_offsets(name) for name in c.attention_layers),
    )


def random_inputs(references: int, height: int, width: int, seed: int, unit: float = 1.0) -> tuple:
    """A scene with plausible cameras: ScanNet-like K, references 5-30 cm (x unit) away."""
    rng = np.random.default_rng(seed)
    images = rng.random((1, references + 1, 3, height, width), dtype=np.float32)
    k = np.array(
        [[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]], dtype=np.float32
    )
    transforms = np.repeat(np.eye(4, dtype=np.float32)[None], references, 0)
    for i in range(references):
        angle = np.deg2rad(rng.uniform(-5, 5))
        transforms[i, :2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
        transforms[i, :3, 3] = rng.uniform(-0.3, 0.3, 3) * unit
    return (
        images[:, 0],
        images[:, 1:],
        np.repeat(k[None, None], references + 1, 1),
        transforms[None],
    )


def store_weights_as_fp16(graph: onnx.ModelProto, min_elements: int = 1024) -> None:
    """Keep large float32 initializers as float16 behind a Cast to float32.

    onnxruntime folds the Casts when it loads the model, so it computes in fp32 with the
    fp16-rounded weights (exactly those of an fp16 checkpoint) from a file half the size. The
    graph must hold the network's own weights, not batch-norm-fused ones (see export_onnx).
    """
    casts = []
    for index, initializer in enumerate(list(graph.graph.initializer)):
        if (
            initializer.data_type != onnx.TensorProto.FLOAT
            or np.prod(initializer.dims) < min_elements
        ):
            continue
        half = numpy_helper.from_array(
            numpy_helper.to_array(initializer).astype(np.float16), f"{initializer.name}_fp16"
        )
        casts.append(
            onnx.helper.make_node(
                "Cast", [half.name], [initializer.name], to=onnx.TensorProto.FLOAT
            )
        )
        graph.graph.initializer[index].CopyFrom(half)
    nodes = list(graph.graph.node)
    del graph.graph.node[:]
    graph.graph.node.extend(casts + nodes)


def export_onnx(
    model: MVS2D, out: Path, metadata: ModelMetadata, fp16_weights: bool = False
) -> None:
    """Trace ``model`` (eval mode, fp32) to ``out`` with ``metadata`` as metadata_props
    (``fp16_weights``: see :func:`store_weights_as_fp16`).

    The tracer leaves modules in its own state, so a copy is traced and ``model`` is untouched.
    """
    model = copy.deepcopy(model).float().eval()
    names = output_names(model.config.confidence_head, model.config.attention_layers)
    inputs = list(input_ranks(metadata.attention_layers))
    example = graph_feed(metadata, *random_inputs(2, 64, 96, seed=0))
    axes = {"source": {0: "batch", 2: "height", 3: "width"}}
    if metadata.attention_layers:
        axes["references"] = {0: "batch", 1: "references", 3: "height", 4: "width"}
    for stage, stride in zip(metadata.attention_layers, metadata.attention_strides, strict=True):
        stage_axes = {0: "batch", 1: "references", 3: f"height_{stride}", 4: f"width_{stride}"}
        axes.update(
            dict.fromkeys((*sampling_names(stage), matching_logits_name(stage)), stage_axes)
        )
        axes[reference_keys_name(stage)] = stage_axes
    maps = map_outputs(model.config.confidence_head)
    axes.update(dict.fromkeys(maps, {0: "batch", 2: "height", 3: "width"}))
    with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
        # Known and harmless: the TorchScript exporter is "legacy" (the dynamo one does not take
        # this graph's dynamic shapes yet), and strided Slices are left unfolded.
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message="Constant folding - Only steps=1.*")
        warnings.filterwarnings("ignore", message="The feature will be removed.*")
        traced = Path(folder) / "model.onnx"
        torch.onnx.export(
            _Exported(model).eval(),
            tuple(torch.from_numpy(example[name]) for name in inputs),
            str(traced),
            dynamo=False,
            opset_version=OPSET,
            input_names=inputs,
            output_names=list(names),
            dynamic_axes=axes,
            # With fp16 storage, keep batch norms as nodes: folded into the convolutions first,
            # the fused weights would be rounded too (onnxruntime fuses them at load, in fp32).
            do_constant_folding=not fp16_weights,
        )
        graph = onnx.load(str(traced))
    for key, value in metadata.to_props().items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, value
    graph.producer_name = "mvs2d-export"
    if fp16_weights:
        store_weights_as_fp16(graph)
    onnx.checker.check_model(graph, full_check=True)
    onnx.save(graph, str(out))


def verify_onnx(model: MVS2D, path: Path, threads: int = 0) -> float:
    """Worst max |onnxruntime - torch| over :data:`VERIFY_CASES` and the outputs other than
    confidence, each relative to its own scale (:func:`_output_scale`).

    Raises RuntimeError past :data:`VERIFY_TOLERANCE`, or where confidence differs by more than
    :data:`CONFIDENCE_TOLERANCE` on more than :data:`CONFIDENCE_OUTLIERS` of the pixels.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = output_names(model.config.confidence_head, model.config.attention_layers)
    metadata = model_metadata(model, "", "")
    unit = DEPTH_UNITS[model.config.depth_unit]
    span = model.config.max_depth - model.config.min_depth
    worst = 0.0
    for seed, (references, height, width) in enumerate(VERIFY_CASES):
        inputs = random_inputs(references, height, width, seed=seed + 1, unit=unit)
        ours = session.run(list(names), graph_feed(metadata, *inputs))
        with torch.inference_mode():
            theirs = model(*(torch.from_numpy(x) for x in inputs))
        for name, value in zip(names, ours, strict=True):
            case = f"N={references} {height}x{width} {name}"
            expected = theirs[name].numpy()
            error = _difference(value, expected, case)
            if name != "confidence":
                scale = _output_scale(name, expected, span)
                print(
                    f"verify {case}: max |onnxruntime - torch| = {error.max():.3g} "
                    f"({error.max() / scale:.2g} of {scale:.3g})"
                )
                worst = max(worst, float(error.max()) / scale)
                continue
            print(f"verify {case}: max |onnxruntime - torch| = {error.max():.3g}")
            outliers = float((error > CONFIDENCE_TOLERANCE).mean())
            if outliers > CONFIDENCE_OUTLIERS:
                raise RuntimeError(
                    f"{case}: confidence differs by more than {CONFIDENCE_TOLERANCE} on "
                    f"{outliers:.1%} of pixels (at most {CONFIDENCE_OUTLIERS:.0%}): "
                    "the export is wrong"
                )
    if worst > VERIFY_TOLERANCE:
        raise RuntimeError(
            f"onnxruntime differs from PyTorch by {worst:.3g} of an output's scale "
            f"(tolerance {VERIFY_TOLERANCE}): the export is wrong"
        )
    return worst


def _output_scale(name: str, expected: np.ndarray, span: float) -> float:
    """What an output's error is measured against: the depth range (model units) for the maps in
    depth units (depth, uncertainty); for matching logits and reference keys, whose size depends
    on the weights, the largest finite |value| PyTorch gives (1 where all are 0)."""
    if name in map_outputs(has_uncertainty=True):
        return span
    finite = np.abs(expected[np.isfinite(expected)])
    return float(finite.max()) if finite.size and finite.max() > 0 else 1.0


def _difference(ours: np.ndarray, theirs: np.ndarray, case: str) -> np.ndarray:
    """|ours - theirs|, 0 where both hold the same infinity; raises where either holds NaN or
    only one is infinite (a difference that no tolerance can judge)."""
    same_infinity = np.isinf(ours) & (ours == theirs)
    error = np.where(same_infinity, 0.0, np.abs(ours - np.where(same_infinity, 0.0, theirs)))
    if not np.isfinite(error).all():
        raise RuntimeError(f"{case}: onnxruntime and torch disagree on NaN or Inf values")
    return error


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mvs2d-export", description="Export MVS2D to ONNX.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--official-checkpoint", type=Path, help="original release model.pth")
    source.add_argument("--checkpoint", type=Path, help="mvs2d safetensors checkpoint")
    parser.add_argument(
        "--variant", choices=sorted(RELEASE_VARIANTS), help="with --official-checkpoint"
    )
    parser.add_argument(
        "--reference-trunk",
        type=Path,
        metavar="TRUNK",
        help="with --checkpoint: a slim reference trunk distilled for it (mvs2d-distill); the "
        "references' keys then come from it",
    )
    parser.add_argument("--out", type=output_file, required=True)
    parser.add_argument("--training-data", help="what the weights were trained on (metadata)")
    parser.add_argument(
        "--int8",
        type=output_file,
        help="also write an int8 (QDQ) twin here: NNCF, accuracy-controlled on rendered scenes "
        "(minutes); its accuracy is recorded with the validation",
    )
    parser.add_argument(
        "--validation-scenes",
        type=scene_count,
        default=8,
        metavar="N",
        help="rendered scenes per size on which reduced precisions are measured against fp32 "
        "and recorded in the model (0: record none, so serving never picks one by itself)",
    )
    parser.add_argument(
        "--validation-frames",
        type=Path,
        action="append",
        default=[],
        metavar="FOLDER",
        help="also measure on a ScanNet-style folder (frames 2, 3, 4; repeatable)",
    )
    parser.add_argument(
        "--working-resolutions",
        metavar="HxW,...",
        help="choose the default working resolution among these by measurement (best AbsRel "
        "on the validation data with a 640x480, 2-reference request within 0.25 s on this "
        "machine) and record it; default: the training resolution",
    )
    parser.add_argument(
        "--fp16-weights",
        action="store_true",
        help="store weights as fp16 (half the file; computes in fp32)",
    )
    parser.add_argument(
        "--matching-ranks",
        type=_ranks,
        metavar="R,...",
        help="fold each attention stage's queries and keys to R channels (one R per stage, in "
        "order; model_export.low_rank_matching): the head samples R channels instead of the "
        "checkpoint's; measured against the unfolded network on the validation data, recorded, "
        "and refused past a 1%% AbsRel change",
    )
    args = parser.parse_args(argv)
    from model_export.validation import VALIDATION_FRAMES

    for folder in args.validation_frames:
        problem = scannet_folder_problem(folder, list(VALIDATION_FRAMES))
        if problem:
            parser.error(f"--validation-frames {problem}")
    candidates = []
    if args.working_resolutions:
        try:
            candidates = parse_sizes(args.working_resolutions)
        except ValueError as err:
            parser.error(f"--working-resolutions: {err}")
        if not (args.validation_scenes or args.validation_frames):
            parser.error("--working-resolutions needs validation data (--validation-scenes N)")
    if args.matching_ranks and not (args.validation_scenes or args.validation_frames):
        parser.error("--matching-ranks needs validation data (--validation-scenes N)")
    if args.reference_trunk and not args.checkpoint:
        parser.error("--reference-trunk needs --checkpoint (the one it was distilled for)")
    try:
        if args.official_checkpoint:
            if not args.variant:
                parser.error("--official-checkpoint needs --variant")
            model = load_official_checkpoint(args.official_checkpoint, args.variant)
            weights = f"original MVS2D release checkpoint {args.official_checkpoint.name}"
            training_data = args.training_data or {"dtu": "DTU", "demon": "DeMoN"}.get(
                args.variant, "ScanNet"
            )
        else:
            model = load_checkpoint(args.checkpoint, args.reference_trunk)
            metadata = read_checkpoint_metadata(args.checkpoint)
            weights = metadata.get("weights", f"mvs2d checkpoint {args.checkpoint.name}")
            if args.reference_trunk:
                weights += f"; references' keys from the slim trunk {args.reference_trunk.name}"
            training_data = args.training_data or metadata.get("training_data", "unknown")
    except CheckpointError as err:
        print(f"mvs2d-export: {err}", file=sys.stderr)
        return 2
    if args.fp16_weights:  # verify against the network with the weights the file holds
        model = model.half().float()
    metadata = model_metadata(model, training_data, weights)
    if args.matching_ranks:
        stages = model.config.attention_layers
        if len(args.matching_ranks) != len(stages):
            parser.error(
                f"--matching-ranks: {len(args.matching_ranks)} ranks for the "
                f"{len(stages)} attention stages {list(stages)}"
            )
        try:
            model, metadata = _fold(
                model, metadata, dict(zip(stages, args.matching_ranks, strict=True)), args
            )
        except ValueError as err:
            print(f"mvs2d-export: --matching-ranks: {err}", file=sys.stderr)
            return 1
    export_onnx(model, args.out, metadata, args.fp16_weights)
    try:
        worst = verify_onnx(model, args.out)
    except RuntimeError as err:
        print(f"mvs2d-export: {err}", file=sys.stderr)
        args.out.unlink()
        return 1
    print(f"wrote {args.out}: verified against PyTorch, worst {worst:.2e} of an output's scale")
    outputs = [args.out]
    try:
        if args.int8:
            from model_export.quantize import quantize_int8

            outputs.append(args.int8)
            quantize_int8(args.out, args.int8, model.config.training_resolution)
            print(f"wrote {args.int8}: int8 twin")
        if args.validation_scenes or args.validation_frames:
            for path in outputs:
                _record_validation(args.out, path, args.validation_scenes, args.validation_frames)
        if candidates:
            _record_working_resolution(
                args.out, candidates, args.validation_scenes, args.validation_frames
            )
    except BaseException as err:  # a model without the records it was asked for is not left
        for path in outputs:
            path.unlink(missing_ok=True)
        removed = ", ".join(map(str, outputs))
        if isinstance(err, ValueError | OSError):  # the validation data, named by the error
            print(f"mvs2d-export: {err}; removed {removed}", file=sys.stderr)
            return 1
        print(f"mvs2d-export: stopped; removed {removed}", file=sys.stderr)
        raise
    return 0


def _ranks(text: str) -> list[int]:
    """``--matching-ranks``: comma-separated positive integers."""
    try:
        ranks = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None
    if not all(r > 0 for r in ranks):
        raise argparse.ArgumentTypeError(f"ranks must be positive, got {text!r}")
    return ranks


def _fold(
    model: MVS2D, metadata: ModelMetadata, ranks: dict[str, int], args: argparse.Namespace
) -> tuple[MVS2D, ModelMetadata]:
    """``model`` with its matching folded to ``ranks`` and ``metadata`` recording it; raises
    ValueError for a rank the model cannot take or a fold past the 1% AbsRel bound."""
    from model_export.low_rank_matching import fold_measured
    from mvs2d_contract.runtime import MAX_ABSREL_CHANGE

    folded, record = fold_measured(
        model, metadata, ranks, args.validation_scenes, args.validation_frames, args.fp16_weights
    )
    for stage, rank in ranks.items():
        print(
            f"{stage}: queries and keys {record['channels'][stage]} -> {rank} channels, "
            f"{record['energy'][stage]:.4%} of the matching's energy kept"
        )
    for name, measured in record["data"].items():
        print(
            f"fold on {name}: AbsRel {measured['absrel_unfolded']:.4f} -> {measured['absrel']:.4f}"
            f" ({measured['absrel_change']:+.2%})"
        )
    if abs(record["absrel_change"]) > MAX_ABSREL_CHANGE:
        raise ValueError(
            f"the fold changes AbsRel by {record['absrel_change']:+.2%} (worst data set), past "
            f"{MAX_ABSREL_CHANGE:.0%}: raise the ranks"
        )
    weights = (
        f"{metadata.weights}; queries and keys folded to ranks {'/'.join(map(str, ranks.values()))}"
    )
    return folded, replace(metadata, weights=weights, matching_fold=record)


def _record_working_resolution(
    model: Path, candidates: list[tuple[int, int]], scenes: int, frames: list[Path]
) -> None:
    """Choose ``model``'s default working resolution by measurement and record it in it."""
    from model_export.working_resolution import (
        MAX_LATENCY_S,
        near_limit,
        record_working_resolution,
    )

    record = record_working_resolution(model, candidates, scenes, frames)
    for name, measured in record["candidates"].items():
        print(
            f"{model}: {name} AbsRel {measured['absrel']:.4f}, {measured['seconds']:.3f} s "
            f"(median {measured['median_seconds']:.3f} s; {record['path']}, 640x480 with 2 "
            "references)"
        )
    height, width = record["chosen"]
    print(f"{model}: default working resolution {height}x{width} ({record['rule']})")
    for name in near_limit(record["candidates"], MAX_LATENCY_S):
        print(
            f"{model}: warning: {name} took {record['candidates'][name]['seconds']:.3f} s, near "
            f"the {MAX_LATENCY_S} s limit: another run on this machine may choose otherwise"
        )


def _record_validation(reference: Path, candidate: Path, scenes: int, frames: list[Path]) -> None:
    """Measure ``candidate``'s reduced precisions against ``reference`` and record them in it."""
    from model_export.validation import validate_precisions, write_metadata

    records, skipped = validate_precisions(reference, candidate, scenes, frames)
    write_metadata(candidate, validation=records)
    for path, record in records.items():
        print(
            f"{candidate}: {path} AbsRel {record['absrel_fp32']:.4f} (fp32) -> "
            f"{record['absrel']:.4f}, change {record['absrel_change']:+.2%} (worst data set)"
        )
    for line in skipped:
        print(f"{candidate}: {line}")
