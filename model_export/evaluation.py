"""``mvs2d-eval``: the paper's depth metrics for our models, ONNX files and the plane-sweep
baseline, on the synthetic test split and on ScanNet-style folders; a printed table and JSON.

Predictions are made at the model's training resolution (images resized, intrinsics scaled),
brought back to the ground truth's size with nearest-neighbour resizing, and scored without
median scaling over pixels whose ground truth is inside the model's depth range.
"""

import argparse
import json
import math
import sys
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from model_export.arguments import named_file, output_file
from model_export.checkpoint import CheckpointError, load_checkpoint
from model_export.data.pose_noise import perturb_references
from model_export.data.synthetic import Framing, SyntheticDataset
from model_export.inputs import network_inputs
from model_export.metrics import METRIC_NAMES, depth_metrics, mean_metrics, median_abs_rel
from model_export.mvs2d import MVS2D, inverse_depth_range
from model_export.official import load_official_checkpoint
from model_export.plane_sweep import plane_sweep_depth
from mvs2d_contract import POSE_CONVENTIONS, ContractError, scale_intrinsics, to_world_to_camera
from mvs2d_contract.onnx_io import ModelMetadata, graph_feed, load_model, parse_sizes
from mvs2d_contract.rotation_refinement import (
    first_pass_resolution,
    refined_depth_scale,
    refined_poses,
)
from mvs2d_contract.runtime import (
    ExecutionPath,
    PathUnavailable,
    create_sessions,
    session_options,
    unavailable_reason,
)

SCENE_KINDS = ("room", "clutter")
"""Rendered scene kinds, by the renderer's ``kind`` index."""


@dataclass
class Sample:
    """One evaluation item: ``images`` [V, 3, h, w] float in [0, 1] (source first),
    ``intrinsics`` [V, 3, 3] at (h, w), ``world_to_camera`` [V, 4, 4] float64, ``depth`` [h, w]
    ground truth of the source (0 = none)."""

    name: str
    images: torch.Tensor
    intrinsics: torch.Tensor
    world_to_camera: torch.Tensor
    depth: np.ndarray
    kind: str = ""
    """``room`` or ``clutter`` for rendered scenes; empty for real frames."""


def synthetic_test_split(
    count: int, size: tuple[int, int], views: int = 3, pan_degrees: float | None = None
) -> Iterator[Sample]:
    """The first ``count`` test scenes, whole ``size`` frames (``pan_degrees``: the same scenes
    and sources, references that pan; see :class:`model_export.data.synthetic.Framing`)."""
    framing = Framing(size, pan_degrees=pan_degrees)
    dataset = SyntheticDataset("test", count, views, size, framings=(framing,))
    return rendered_samples(dataset, "synthetic")


def rendered_samples(dataset: SyntheticDataset, prefix: str) -> Iterator[Sample]:
    """The samples of a rendered dataset, named ``prefix-<index>``."""
    for index in range(len(dataset)):
        s = dataset[index]
        yield Sample(
            f"{prefix}-{index}",
            s["images"],
            s["intrinsics"],
            s["world_to_camera"],
            s["depths"][0].numpy(),
            SCENE_KINDS[int(s["kind"])],
        )


def scannet_folder_problem(folder: Path, frames: list[int]) -> str | None:
    """What :func:`scannet_folder` would miss in ``folder`` for ``frames`` (source first), or
    None: checked before any model runs."""
    needed = [folder / "intrinsics.txt", folder / "depth" / f"{frames[0]:06d}.png"]
    for frame in frames:
        needed += [folder / "rgb" / f"{frame:06d}.jpg", folder / "pose" / f"{frame:06d}.txt"]
    missing = [str(path.relative_to(folder)) for path in needed if not path.is_file()]
    if missing:
        layout = "a ScanNet-style folder: rgb/, depth/, pose/, intrinsics.txt"
        return f"{folder}: no {', '.join(missing)} ({layout})"
    return None


def scannet_folder(
    folder: Path, source: int, references: list[int], pose_convention: str = "world_to_camera"
) -> Iterator[Sample]:
    """A ScanNet-style folder: ``rgb/%06d.jpg``, ``depth/%06d.png`` (mm), ``pose/%06d.txt``
    (4x4, in ``pose_convention``), ``intrinsics.txt`` (3x3 at the rgb size)."""
    frames = [source, *references]
    images = []
    for frame in frames:
        path = folder / "rgb" / f"{frame:06d}.jpg"
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise (
                ValueError(f"{path}: not an image") if path.is_file() else FileNotFoundError(path)
            )
        images.append(
            torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255
        )
    poses = np.stack([np.loadtxt(folder / "pose" / f"{frame:06d}.txt") for frame in frames])
    k = np.loadtxt(folder / "intrinsics.txt")[:3, :3]
    depth_path = folder / "depth" / f"{source:06d}.png"
    depth_mm = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if depth_mm is None:
        raise ValueError(f"{depth_path}: not a depth PNG")
    yield Sample(
        f"{folder.name}-{source:06d}",
        torch.stack(images),
        torch.from_numpy(np.repeat(k[None], len(frames), 0)).float(),
        torch.from_numpy(to_world_to_camera(poses, pose_convention)),
        depth_mm.astype(np.float64) / 1000.0,
    )


Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""(source, references, intrinsics, ref_from_source) at the working size -> depth [B, 1, H, W]."""


def network_predictor(model: MVS2D) -> Predictor:
    model = model.eval()

    def predict(*inputs: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return model(*inputs)["depth"]

    return predict


def onnx_predictor(
    path: Path, execution: ExecutionPath, threads: int = 0
) -> tuple[Predictor, ModelMetadata]:
    """An exported model run by onnxruntime on ``execution`` (as the service runs it: the grids
    built in float64 from the cameras, ``mvs2d_contract.runtime``'s sessions: the graph split at
    the reference keys), and its metadata.

    Raises ``PathUnavailable`` where this machine or this model cannot run ``execution``."""
    model, metadata = load_model(path)
    reason = unavailable_reason(execution, metadata)
    if reason is not None:
        raise PathUnavailable(f"{execution} cannot run {path.name} here: {reason}")
    sessions = create_sessions(model, metadata, execution, session_options(execution, threads))

    def predict(*inputs: torch.Tensor) -> torch.Tensor:
        arrays = tuple(np.ascontiguousarray(t.numpy()) for t in inputs)
        depth = sessions.run(["depth"], graph_feed(metadata, *arrays))[0]
        return torch.from_numpy(depth)

    return predict, metadata


def rotation_refining(predict: Predictor, default_pixels: int) -> Predictor:
    """``predict`` run twice, each reference's rotation refined in between through the first
    pass's depth, as the service does with ``refine_rotations``: once where none is turned, and
    the first pass and the search at :func:`first_pass_resolution` of the working size for a
    model whose default working resolution has ``default_pixels`` (the views area-downsampled,
    the intrinsics scaled), the second pass then always at the working size, its depth times
    ``refined_depth_scale`` where a reference turned."""

    def refined(source, references, intrinsics, ref_from_source) -> torch.Tensor:
        size = tuple(source.shape[-2:])
        first_size = first_pass_resolution(size, default_pixels)
        if first_size == size:
            views = source, references, intrinsics
        else:
            k = scale_intrinsics(intrinsics.double().numpy(), size, first_size)
            views = (
                F.interpolate(source, size=first_size, mode="area"),
                F.interpolate(references[0], size=first_size, mode="area")[None],
                torch.from_numpy(k).float(),
            )
        first = predict(*views, ref_from_source)
        poses, angles = refined_poses(
            views[0][0].numpy(),
            list(views[1][0].numpy()),
            views[2][0].double().numpy(),
            ref_from_source[0].double().numpy(),
            first[0, 0].float().numpy(),
        )
        turned = bool(np.any(angles > 0))
        if first_size == size and not turned:
            return first
        final = predict(source, references, intrinsics, torch.from_numpy(poses).float()[None])
        if not turned:
            return final
        scale = refined_depth_scale(
            source[0].numpy(),
            list(references[0].numpy()),
            intrinsics[0].double().numpy(),
            poses,
            final[0, 0].float().numpy(),
        )
        return final * scale

    return refined


def plane_sweep_predictor(min_depth: float, max_depth: float, count: int) -> Predictor:
    hypotheses = inverse_depth_range(min_depth, max_depth, count)
    return lambda *inputs: plane_sweep_depth(*inputs, hypotheses)


def evaluate(
    predict: Predictor,
    samples: Iterator[Sample],
    size: tuple[int, int],
    depth_range: tuple[float, float],
    pose_noise: tuple[float, float] | None = None,
) -> dict[str, float]:
    """Mean per-image metrics of ``predict`` at working ``size`` (H, W) (``pose_noise``: see
    :func:`per_sample_metrics`)."""
    scored = per_sample_metrics(predict, samples, size, depth_range, pose_noise)
    return mean_metrics([metrics for _, metrics in scored])


def per_sample_metrics(
    predict: Predictor,
    samples: Iterator[Sample],
    size: tuple[int, int],
    depth_range: tuple[float, float],
    pose_noise: tuple[float, float] | None = None,
) -> list[tuple[Sample, dict[str, float]]]:
    """Each sample with its metrics. ``pose_noise`` (degrees, metres): the references' poses are
    perturbed by that much before the network sees them (the same perturbation for a sample
    every time: seeded by its name); the ground truth is untouched."""
    scored = []
    for sample in samples:
        own_size = tuple(sample.images.shape[-2:])
        images = (
            F.interpolate(sample.images, size=size, mode="area")
            if own_size != size
            else sample.images
        )
        k = torch.from_numpy(scale_intrinsics(sample.intrinsics.numpy(), own_size, size)).float()
        poses = sample.world_to_camera
        if pose_noise is not None:
            rng = np.random.default_rng(zlib.crc32(sample.name.encode()))
            poses = torch.from_numpy(perturb_references(poses.numpy(), *pose_noise, rng))
        inputs = network_inputs(images[None], k[None], poses[None])
        depth = predict(*inputs)[0, 0].float().numpy()
        gt = sample.depth
        depth = cv2.resize(depth, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)
        scored.append((sample, depth_metrics(depth, gt, *depth_range)))
    return scored


@dataclass(frozen=True)
class Method:
    """One row group of the table: a predictor and what it was made for."""

    name: str
    predict: Predictor
    size: tuple[int, int]
    """Default working size (H, W): the training resolution."""
    depth_range: tuple[float, float]
    num_hypotheses: int
    default_pixels: int
    """Pixels of the working resolution the model serves at by default: an ONNX file's recorded
    default, else the training resolution (what refined rotations' first pass runs at,
    ``first_pass_resolution``)."""

    @classmethod
    def of_model(cls, name: str, model: MVS2D) -> "Method":
        c = model.config
        return cls(
            name,
            network_predictor(model),
            c.training_resolution,
            (c.min_depth, c.max_depth),
            c.num_hypotheses,
            math.prod(c.training_resolution),
        )

    @classmethod
    def of_onnx(cls, name: str, path: Path, execution: ExecutionPath) -> "Method":
        predict, m = onnx_predictor(path, execution)
        return cls(
            f"{name} ({execution})",
            predict,
            m.training_resolution,
            (m.min_depth, m.max_depth),
            m.num_hypotheses,
            math.prod(m.default_resolution),
        )


TABLE_COLUMNS: tuple[str, ...] = (*METRIC_NAMES, "abs_rel_median")
"""A row's columns: the mean of each metric over the images, then the median AbsRel."""


def row_metrics(per_sample: list[dict[str, float]]) -> dict[str, float]:
    """A table row's values (:data:`TABLE_COLUMNS`) from its images' metrics."""
    return {**mean_metrics(per_sample), "abs_rel_median": median_abs_rel(per_sample)}


def format_table(rows: list[tuple[str, str, dict[str, float]]]) -> str:
    """A Markdown table: method, dataset, then :data:`TABLE_COLUMNS`."""
    header = "| method | data | " + " | ".join(TABLE_COLUMNS) + " |"
    lines = [header, "|" + " --- |" * (len(TABLE_COLUMNS) + 2)]
    for method, data, metrics in rows:
        lines.append(
            f"| {method} | {data} | "
            + " | ".join(f"{metrics[n]:.3f}" for n in TABLE_COLUMNS)
            + " |"
        )
    return "\n".join(lines)


def _resolutions(text: str) -> list[tuple[int, int]]:
    try:
        return parse_sizes(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected HxW[,HxW...]: {err}") from None


def scene_count(text: str) -> int:
    """argparse type: a number of scenes, >= 0."""
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return int(text)


def _pose_noise(text: str) -> tuple[float, float]:
    try:
        degrees, metres = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DEG,METRES, got {text!r}") from None
    if not (0 <= degrees < math.inf and 0 <= metres < math.inf):
        raise argparse.ArgumentTypeError(f"pose noise must be finite and >= 0, got {text!r}")
    if degrees == metres == 0:
        raise argparse.ArgumentTypeError("pose noise 0,0 is the clean row, which is always there")
    return degrees, metres


def _pan(text: str) -> float:
    try:
        return Framing((32, 32), pan_degrees=float(text)).pan_degrees
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}: {err}") from None


def _method_rows(
    method: Method,
    args: argparse.Namespace,
    size: tuple[int, int],
    noise: tuple[float, float] | None,
) -> list[tuple[str, str, dict[str, float]]]:
    """The table rows of one method at one working size and pose noise."""
    suffix = f" at {size[0]}x{size[1]}" + (
        f", poses +{noise[0]} deg / {noise[1]} m" if noise else ""
    )
    rows = []
    pans = [None] + ([args.pan] if args.pan is not None else []) if args.synthetic else []
    for pan in pans:
        scored = per_sample_metrics(
            method.predict,
            synthetic_test_split(args.synthetic, size, pan_degrees=pan),
            size,
            method.depth_range,
            noise,
        )
        split = "synthetic test" + (f", references panned {pan:g} deg" if pan is not None else "")
        groups = {f"{split} ({args.synthetic})": scored}
        if args.by_kind:
            for kind in SCENE_KINDS:
                of_kind = [(s, m) for s, m in scored if s.kind == kind]
                if of_kind:
                    groups[f"{split}, {kind} scenes ({len(of_kind)})"] = of_kind
        for label, group in groups.items():
            rows.append((method.name, label + suffix, row_metrics([m for _, m in group])))
    for folder in args.scannet:
        samples = scannet_folder(folder, args.frames[0], args.frames[1:], args.pose_convention)
        scored = per_sample_metrics(method.predict, samples, size, method.depth_range, noise)
        rows.append((method.name, folder.name + suffix, row_metrics([m for _, m in scored])))
    return rows


def _official_spec(text: str) -> tuple[str, Path, str]:
    """``--official-checkpoint NAME=PATH:VARIANT``."""
    name, path, variant = named_file(text, ":")
    if not variant:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH:VARIANT, got {text!r}")
    return name, path, variant


def _onnx_spec(text: str) -> tuple[str, Path, ExecutionPath]:
    """``--onnx NAME=PATH[@PROVIDER/PRECISION]`` (default cpu/fp32)."""
    name, path, execution = named_file(text, "@")
    provider, slash, precision = (execution or "cpu/fp32").partition("/")
    if not slash or not provider or not precision:
        raise argparse.ArgumentTypeError(
            f"expected NAME=PATH@PROVIDER/PRECISION (e.g. @openvino/bf16), got {text!r}"
        )
    return name, path, ExecutionPath(provider, precision)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mvs2d-eval", description="Depth metrics of models and baselines."
    )
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        type=named_file,
        metavar="NAME=PATH",
        help="an mvs2d safetensors checkpoint (repeatable)",
    )
    parser.add_argument(
        "--official-checkpoint",
        action="append",
        default=[],
        type=_official_spec,
        metavar="NAME=PATH:VARIANT",
        help="an original release model.pth (repeatable)",
    )
    parser.add_argument(
        "--onnx",
        action="append",
        default=[],
        type=_onnx_spec,
        metavar="NAME=PATH[@PROVIDER/PRECISION]",
        help="an exported model run by onnxruntime on one execution path, as the service runs it "
        "(default cpu/fp32; e.g. @openvino/bf16; repeatable)",
    )
    parser.add_argument("--plane-sweep", action="store_true", help="add the plane-sweep baseline")
    parser.add_argument(
        "--refine-rotations",
        action="store_true",
        help="also each model with its references' rotations refined (run twice; the "
        "service's refine_rotations), rows named 'NAME, rotations refined'",
    )
    parser.add_argument(
        "--synthetic", type=scene_count, default=0, metavar="N", help="first N test-split scenes"
    )
    parser.add_argument(
        "--scannet",
        type=Path,
        action="append",
        default=[],
        metavar="FOLDER",
        help="a ScanNet-style folder (repeatable)",
    )
    parser.add_argument(
        "--frames",
        type=int,
        nargs="+",
        default=[2, 3, 4],
        help="source then reference frame ids in the ScanNet folders",
    )
    parser.add_argument(
        "--pose-convention",
        default="world_to_camera",
        choices=POSE_CONVENTIONS,
    )
    sizes = parser.add_mutually_exclusive_group()
    sizes.add_argument(
        "--size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help="working size (default: training size)",
    )
    sizes.add_argument(
        "--resolutions",
        type=_resolutions,
        metavar="HxW,HxW",
        help="several working sizes, one row each (synthetic scenes are rendered at each)",
    )
    parser.add_argument(
        "--pose-noise",
        type=_pose_noise,
        action="append",
        default=[],
        metavar="DEG,METRES",
        help="also rows with every reference turned by DEG degrees and moved by METRES "
        "(repeatable: one set of rows per level, e.g. 1,0 and 0,0.02 to take rotation and "
        "translation apart)",
    )
    parser.add_argument(
        "--pan",
        type=_pan,
        metavar="DEG",
        help="also synthetic rows with the same scenes' references panned by up to DEG degrees "
        "(they look the source's way, turned, instead of at what it looks at; 0-15)",
    )
    parser.add_argument(
        "--by-kind",
        action="store_true",
        help="also synthetic rows per scene kind (rooms, clutter)",
    )
    parser.add_argument("--json", type=output_file, help="write the results here too")
    args = parser.parse_args(argv)
    if args.size:
        try:
            parse_sizes("x".join(str(v) for v in args.size))
        except ValueError as err:
            parser.error(f"--size: {err}")
    if len(args.frames) < 2:
        parser.error("--frames: a source and at least one reference")
    for folder in args.scannet:
        problem = scannet_folder_problem(folder, args.frames)
        if problem:
            parser.error(f"--scannet {problem}")

    methods: list[Method] = []
    try:
        for name, path, _ in args.checkpoint:
            methods.append(Method.of_model(name, load_checkpoint(path)))
        for name, path, variant in args.official_checkpoint:
            methods.append(Method.of_model(name, load_official_checkpoint(path, variant)))
    except CheckpointError as err:
        parser.error(str(err))
    for name, path, execution in args.onnx:
        try:
            methods.append(Method.of_onnx(name, path, execution))
        except ContractError as err:
            parser.error(f"--onnx {name}={path}@{execution}: {err}")
    if args.refine_rotations:
        methods += [
            replace(
                m,
                name=f"{m.name}, rotations refined",
                predict=rotation_refining(m.predict, m.default_pixels),
            )
            for m in methods
        ]
    if args.plane_sweep:
        first = methods[0] if methods else None
        low, high = first.depth_range if first else (0.3, 10.1)
        count = first.num_hypotheses if first else 32
        methods.append(
            Method(
                "plane-sweep NCC",
                plane_sweep_predictor(low, high, count),
                (192, 256),
                (low, high),
                count,
                192 * 256,
            )
        )
    if not methods:
        parser.error(
            "nothing to evaluate: give --checkpoint, --official-checkpoint, --onnx or --plane-sweep"
        )
    if not args.synthetic and not args.scannet:
        parser.error("no data: give --synthetic N and/or --scannet FOLDER")
    noises = [None, *dict.fromkeys(args.pose_noise)]
    rows = []
    for method in methods:
        for size in args.resolutions or [tuple(args.size) if args.size else method.size]:
            for noise in noises:
                rows += _method_rows(method, args, size, noise)
        print(f"evaluated {method.name}", file=sys.stderr)
    print(format_table(rows))
    if args.json:
        args.json.write_text(
            json.dumps([{"method": m, "data": d, **v} for m, d, v in rows], indent=2)
        )
    return 0
