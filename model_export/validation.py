"""Reduced-precision paths measured against fp32, and the record written into the model file.

``mvs2d-export`` runs every reduced-precision path this machine has (``openvino/bf16`` for a float
model; ``cpu/int8`` and ``openvino/int8`` for an int8 twin) on rendered validation scenes (and on
real frames when given), next to ``cpu/fp32`` of the float model, and stores per path:

``absrel_fp32``, ``absrel`` and ``absrel_change`` (the worst relative change over the data sets,
signed), the per-data-set numbers, the CPU and the date. The service's ``auto`` takes a reduced
precision only where |absrel_change| <= ``mvs2d_contract.runtime.MAX_ABSREL_CHANGE``.
"""

import datetime
import platform
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import onnx

from model_export.data.synthetic import SyntheticDataset
from model_export.evaluation import (
    Sample,
    evaluate,
    onnx_predictor,
    rendered_samples,
    scannet_folder,
)
from model_export.training.datasets import VALIDATION_SEED_BASE
from mvs2d_contract.onnx_io import ModelMetadata, read_metadata
from mvs2d_contract.runtime import ExecutionPath, unavailable_reason

VALIDATION_FRAMES = (2, 3, 4)
"""The frames of a ScanNet-style validation folder: source, then references."""

REDUCED_PATHS = {
    "none": (ExecutionPath("openvino", "bf16"),),
    "int8": (ExecutionPath("cpu", "int8"), ExecutionPath("openvino", "int8")),
}
"""The reduced-precision paths worth measuring, by the file's quantization."""
REFERENCE_PATH = ExecutionPath("cpu", "fp32")
VALIDATION_VIEWS = 3
HIGH_RESOLUTION = (480, 640)
"""Validated too where the model trains smaller: callers ask for it, and bf16 loses most there."""


def write_metadata(path: Path, **fields) -> None:
    """Replace metadata ``fields`` (e.g. ``validation``) of ``path``; the graph is untouched."""
    model = onnx.load(str(path))
    props = {p.key: p.value for p in model.metadata_props}
    metadata = ModelMetadata.from_props(props)
    props = {**props, **replace(metadata, **fields).to_props()}
    del model.metadata_props[:]
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))


def validation_data(
    metadata: ModelMetadata,
    scenes: int,
    frames: list[Path],
    rendered: Callable[[int, tuple[int, int]], Iterator[Sample]] | None = None,
    label: str = "rendered validation scenes",
) -> dict[str, tuple[tuple[int, int], Callable[[], Iterator[Sample]]]]:
    """Data set name -> (working size, samples), at the training size and at 480x640.

    ``rendered(count, size)`` makes the rendered samples (default: the validation seeds, apart
    from training and from the test split)."""
    sizes = [metadata.training_resolution]
    if metadata.training_resolution != HIGH_RESOLUTION:
        sizes.append(HIGH_RESOLUTION)
    return {
        name: (size, samples)
        for size in sizes
        for name, samples in rendered_validation(scenes, frames, size, rendered, label).items()
    }


def rendered_validation(
    scenes: int,
    frames: list[Path],
    size: tuple[int, int],
    rendered: Callable[[int, tuple[int, int]], Iterator[Sample]] | None = None,
    label: str = "rendered validation scenes",
) -> dict[str, Callable[[], Iterator[Sample]]]:
    """Data set name -> samples at working ``size``: ``scenes`` rendered ones (see
    :func:`validation_data`) and frames 2, 3, 4 of each ScanNet-style folder."""
    rendered = rendered or _rendered
    data = {}
    if scenes:
        data[f"{label} ({scenes}) at {size[0]}x{size[1]}"] = lambda: rendered(scenes, size)
    source, *references = VALIDATION_FRAMES
    for folder in frames:
        data[f"{folder.name} at {size[0]}x{size[1]}"] = lambda folder=folder: scannet_folder(
            folder, source, references
        )
    return data


def _rendered(scenes: int, size: tuple[int, int]) -> Iterator[Sample]:
    dataset = SyntheticDataset("train", scenes, VALIDATION_VIEWS, size, offset=VALIDATION_SEED_BASE)
    return rendered_samples(dataset, "validation")


def validate_precisions(
    reference: Path, candidate: Path, scenes: int, frames: list[Path]
) -> tuple[dict, list[str]]:
    """Measure ``candidate``'s reduced-precision paths against ``reference`` (a float model) on
    ``cpu/fp32``.

    Args:
        reference: the float export; candidate: the same file, or its int8 twin.
        scenes: rendered validation scenes per size; frames: ScanNet-style folders (frames 2, 3, 4).
    Returns:
        (validation records by path, lines saying which paths could not be measured here and why)
    """
    metadata = read_metadata(candidate)
    depth_range = (metadata.min_depth, metadata.max_depth)
    data = validation_data(metadata, scenes, frames)
    baseline, _ = onnx_predictor(reference, REFERENCE_PATH)
    fp32 = {
        name: evaluate(baseline, samples(), size, depth_range)
        for name, (size, samples) in data.items()
    }
    records, skipped = {}, []
    for path in REDUCED_PATHS[metadata.quantization]:
        reason = unavailable_reason(path, metadata)
        if reason is not None:
            skipped.append(f"{path}: not measured ({reason})")
            continue
        predict, _ = onnx_predictor(candidate, path)
        per_data = {}
        for name, (size, samples) in data.items():
            reduced = evaluate(predict, samples(), size, depth_range)["abs_rel"]
            base = fp32[name]["abs_rel"]
            per_data[name] = {
                "absrel_fp32": round(base, 5),
                "absrel": round(reduced, 5),
                "absrel_change": round((reduced - base) / base, 5),
            }
        worst = max(per_data.values(), key=lambda r: abs(r["absrel_change"]))
        records[str(path)] = {
            **worst,
            "data": per_data,
            "cpu": cpu_model(),
            "date": datetime.date.today().isoformat(),
        }
    return records, skipped


def cpu_model() -> str:
    """This machine's CPU model name (Linux ``/proc/cpuinfo``, else what ``platform`` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
