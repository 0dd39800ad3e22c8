"""``mvs2d-eval``: the paper's depth metrics for our models, ONNX files and the plane-sweep
baseline, on the synthetic test split and on ScanNet-style folders; a printed table and JSON.

Predictions are made at the model's training resolution (images resized, intrinsics scaled),
brought back to the ground truth's size with nearest-neighbour resizing, and scored without
median scaling over pixels whose ground truth is inside the model's depth range.
"""

import argparse
import json
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from model_export.checkpoint import load_checkpoint
from model_export.data.synthetic import SyntheticDataset
from model_export.inputs import network_inputs
from model_export.metrics import METRIC_NAMES, depth_metrics, mean_metrics
from model_export.mvs2d import MVS2D, inverse_depth_range
from model_export.official import load_official_checkpoint
from model_export.plane_sweep import plane_sweep_depth
from mvs2d_contract import POSE_CONVENTIONS, scale_intrinsics, to_world_to_camera
from mvs2d_contract.onnx_io import ModelMetadata, graph_feed
from mvs2d_contract.runtime import ExecutionPath, create_session, session_options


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


def synthetic_test_split(count: int, size: tuple[int, int], views: int = 3) -> Iterator[Sample]:
    dataset = SyntheticDataset("test", count, views, size)
    for index in range(len(dataset)):
        s = dataset[index]
        yield Sample(
            f"synthetic-{index}",
            s["images"],
            s["intrinsics"],
            s["world_to_camera"],
            s["depths"][0].numpy(),
        )


def scannet_folder(
    folder: Path, source: int, references: list[int], pose_convention: str = "world_to_camera"
) -> Iterator[Sample]:
    """A ScanNet-style folder: ``rgb/%06d.jpg``, ``depth/%06d.png`` (mm), ``pose/%06d.txt``
    (4x4, in ``pose_convention``), ``intrinsics.txt`` (3x3 at the rgb size)."""
    frames = [source, *references]
    images = []
    for frame in frames:
        bgr = cv2.imread(str(folder / "rgb" / f"{frame:06d}.jpg"), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(folder / "rgb" / f"{frame:06d}.jpg")
        images.append(
            torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255
        )
    poses = np.stack([np.loadtxt(folder / "pose" / f"{frame:06d}.txt") for frame in frames])
    k = np.loadtxt(folder / "intrinsics.txt")[:3, :3]
    depth_mm = cv2.imread(str(folder / "depth" / f"{source:06d}.png"), cv2.IMREAD_UNCHANGED)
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


def onnx_predictor(path: Path, execution: ExecutionPath, threads: int = 0) -> Predictor:
    """An exported model run by onnxruntime on ``execution`` (as the service runs it: the grids
    built in float64 from the cameras, ``mvs2d_contract.runtime``'s session)."""
    session = create_session(str(path), execution, session_options(execution, threads))
    metadata = ModelMetadata.from_props(dict(session.get_modelmeta().custom_metadata_map))

    def predict(*inputs: torch.Tensor) -> torch.Tensor:
        arrays = tuple(np.ascontiguousarray(t.numpy()) for t in inputs)
        depth = session.run(["depth"], graph_feed(metadata, *arrays))[0]
        return torch.from_numpy(depth)

    return predict


def plane_sweep_predictor(min_depth: float, max_depth: float, count: int) -> Predictor:
    hypotheses = inverse_depth_range(min_depth, max_depth, count)
    return lambda *inputs: plane_sweep_depth(*inputs, hypotheses)


def evaluate(
    predict: Predictor,
    samples: Iterator[Sample],
    size: tuple[int, int],
    depth_range: tuple[float, float],
) -> dict[str, float]:
    """Mean per-image metrics of ``predict`` at working ``size`` (H, W)."""
    per_sample = []
    for sample in samples:
        own_size = tuple(sample.images.shape[-2:])
        images = (
            F.interpolate(sample.images, size=size, mode="area")
            if own_size != size
            else sample.images
        )
        k = torch.from_numpy(scale_intrinsics(sample.intrinsics.numpy(), own_size, size)).float()
        inputs = network_inputs(images[None], k[None], sample.world_to_camera[None])
        depth = predict(*inputs)[0, 0].float().numpy()
        gt = sample.depth
        depth = cv2.resize(depth, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)
        per_sample.append(depth_metrics(depth, gt, *depth_range))
    return mean_metrics(per_sample)


def format_table(rows: list[tuple[str, str, dict[str, float]]]) -> str:
    """A Markdown table: method, dataset, then every metric."""
    header = "| method | data | " + " | ".join(METRIC_NAMES) + " |"
    lines = [header, "|" + " --- |" * (len(METRIC_NAMES) + 2)]
    for method, data, metrics in rows:
        lines.append(
            f"| {method} | {data} | " + " | ".join(f"{metrics[n]:.3f}" for n in METRIC_NAMES) + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mvs2d-eval", description="Depth metrics of models and baselines."
    )
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="an mvs2d safetensors checkpoint (repeatable)",
    )
    parser.add_argument(
        "--official-checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH:VARIANT",
        help="an original release model.pth (repeatable)",
    )
    parser.add_argument("--plane-sweep", action="store_true", help="add the plane-sweep baseline")
    parser.add_argument(
        "--synthetic", type=int, default=0, metavar="N", help="first N test-split scenes"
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
    parser.add_argument(
        "--size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help="working size (default: training size)",
    )
    parser.add_argument("--json", type=Path, help="write the results here too")
    args = parser.parse_args(argv)

    methods: list[tuple[str, Predictor, MVS2D | None]] = []
    for spec in args.checkpoint:
        name, _, path = spec.partition("=")
        model = load_checkpoint(path)
        methods.append((name, network_predictor(model), model))
    for spec in args.official_checkpoint:
        name, _, rest = spec.partition("=")
        path, _, variant = rest.rpartition(":")
        model = load_official_checkpoint(path, variant)
        methods.append((name, network_predictor(model), model))
    reference_model = methods[0][2] if methods else None
    config = reference_model.config if reference_model else None
    if args.plane_sweep:
        low, high, count = (
            (config.min_depth, config.max_depth, config.num_hypotheses)
            if config
            else (0.3, 10.1, 32)
        )
        methods.append(("plane-sweep NCC", plane_sweep_predictor(low, high, count), None))
    if not methods:
        parser.error(
            "nothing to evaluate: give --checkpoint, --official-checkpoint or --plane-sweep"
        )
    if not args.synthetic and not args.scannet:
        parser.error("no data: give --synthetic N and/or --scannet FOLDER")
    rows = []
    for name, predict, model in methods:
        size = (
            tuple(args.size)
            if args.size
            else (model.config.training_resolution if model else (192, 256))
        )
        depth_range = (model.config.min_depth, model.config.max_depth) if model else (0.3, 10.1)
        if args.synthetic:
            metrics = evaluate(
                predict, synthetic_test_split(args.synthetic, size), size, depth_range
            )
            rows.append((name, f"synthetic test ({args.synthetic})", metrics))
        for folder in args.scannet:
            samples = scannet_folder(folder, args.frames[0], args.frames[1:], args.pose_convention)
            rows.append((name, folder.name, evaluate(predict, samples, size, depth_range)))
        print(f"evaluated {name}", file=sys.stderr)
    print(format_table(rows))
    if args.json:
        args.json.write_text(
            json.dumps([{"method": m, "data": d, **v} for m, d, v in rows], indent=2)
        )
    return 0
