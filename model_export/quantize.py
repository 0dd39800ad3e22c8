"""An int8 engine: NNCF's post-training quantisation (its ONNX backend) with accuracy control,
calibrated and controlled on rendered scenes.

NNCF quantises the graph (QDQ; per-channel int8 weights kept to 7 bits, ``OverflowFix.ENABLE``,
so that CPUs without VNNI do not saturate), then reverts to float, one group at a time in the
order of their measured harm, the operations that cost the most AbsRel, until the twin is within
``max_change`` of the float model on the control scenes. The attention's dot products and
sampling (``ATTENTION_OPS``) stay float from the start. Scores come from the path the twin would
serve on here (``openvino/int8`` where OpenVINO runs, else ``cpu/int8``): int8 arithmetic
differs between them.

``mvs2d-export --int8`` writes the twin and records its measured accuracy in it on other scenes
(``model_export.validation``); docs/engine.md has the numbers for the bundled model.
"""

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import nncf
import numpy as np
import onnx
from nncf.quantization.advanced_parameters import (
    AdvancedAccuracyRestorerParameters,
    AdvancedQuantizationParameters,
    OverflowFix,
)
from onnx import numpy_helper

from model_export.data.synthetic import SyntheticDataset
from model_export.inputs import network_inputs
from model_export.metrics import depth_metrics
from mvs2d_contract.onnx_io import ModelMetadata, graph_feed
from mvs2d_contract.runtime import (
    ExecutionPath,
    create_session,
    openvino_backend,
    session_options,
)

CALIBRATION_SEED_OFFSET = 800_000_000
"""Calibration and control scenes: seeds apart from training, validation and the test split."""
ATTENTION_OPS = [
    "MatMul",
    "Mul",
    "ReduceSum",
    "ReduceMean",
    "Div",
    "Sub",
    "GridSample",
    "Softmax",
    "ReduceMax",
    "Exp",
    "Log",
]
"""Operation types never quantised, wherever they occur: the attention's dot products, its
sampling, the join of a band's samples and the normalisation of its logits are made of them."""

Item = tuple[dict[str, np.ndarray], np.ndarray]
"""One control scene: the graph's feed, and the source's ground-truth depth [h, w] (0 = none)."""


def rendered_items(metadata: ModelMetadata, size: tuple[int, int], count: int) -> list[Item]:
    """``count`` rendered scenes (3 views) at ``size`` (H, W) as feeds with their depth."""
    items = []
    for sample in SyntheticDataset("train", count, 3, size, offset=CALIBRATION_SEED_OFFSET):
        inputs = network_inputs(
            sample["images"][None], sample["intrinsics"][None], sample["world_to_camera"][None]
        )
        feed = graph_feed(metadata, *(np.ascontiguousarray(t.numpy()) for t in inputs))
        items.append((feed, sample["depths"][0].numpy()))
    return items


def weights_as_initializers(model: onnx.ModelProto) -> onnx.ModelProto:
    """``model`` with each ``Identity`` of an initializer (the exporter's shared trunk weights)
    and each ``Cast`` of one (``--fp16-weights``) replaced by a float32 initializer: NNCF reads
    a convolution's weights only from an initializer."""
    initializers = {tensor.name: tensor for tensor in model.graph.initializer}
    alias, removed = {}, set()
    for node in model.graph.node:
        if node.op_type not in ("Identity", "Cast") or node.input[0] not in initializers:
            continue
        removed.add(node.output[0])
        if node.op_type == "Identity":
            alias[node.output[0]] = node.input[0]
        else:  # the cast's output becomes an initializer of that name
            values = numpy_helper.to_array(initializers[node.input[0]]).astype(np.float32)
            model.graph.initializer.append(numpy_helper.from_array(values, node.output[0]))
    nodes = [node for node in model.graph.node if node.output[0] not in removed]
    for node in nodes:
        node.input[:] = [alias.get(name, name) for name in node.input]
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {name for node in nodes for name in node.input}
    kept = [tensor for tensor in model.graph.initializer if tensor.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    return model


def negative_absrel(
    path: ExecutionPath, depth_range: tuple[float, float]
) -> Callable[[onnx.ModelProto, list[Item]], tuple[float, list[float]]]:
    """NNCF's validation function: a candidate graph run on ``path`` -> (mean, per item) of minus
    AbsRel (NNCF's metric is higher-is-better)."""

    def score(model: onnx.ModelProto, items: list[Item]) -> tuple[float, list[float]]:
        session = create_session(model.SerializeToString(), path, session_options(path, 0))
        values = []
        for feed, gt in items:
            depth = session.run(["depth"], feed)[0][0, 0]
            depth = cv2.resize(depth, gt.shape[::-1], interpolation=cv2.INTER_NEAREST_EXACT)
            values.append(-depth_metrics(depth, gt, *depth_range)["abs_rel"])
        return float(np.mean(values)), values

    return score


def quantize_int8(
    fp32_model: Path,
    out: Path,
    size: tuple[int, int],
    count: int = 16,
    max_change: float | None = 0.01,
) -> None:
    """Write the int8 twin of ``fp32_model`` to ``out``, keeping its metadata (its ``weights``
    entry says how it was quantised, its ``quantization`` is ``int8``, and it holds no validation
    until :mod:`model_export.validation` measures it).

    ``count`` rendered scenes at ``size`` (H, W) calibrate it and control its accuracy: AbsRel at
    most ``max_change`` (relative) above the float model's on them; None: quantise everything
    quantisable, without control (seconds instead of minutes).
    """
    model = onnx.load(str(fp32_model))
    source = {p.key: p.value for p in model.metadata_props}
    metadata = ModelMetadata.from_props(source)
    model = weights_as_initializers(model)
    items = rendered_items(metadata, size, count)
    settings = {
        "preset": nncf.QuantizationPreset.MIXED,
        "subset_size": count,
        "ignored_scope": nncf.IgnoredScope(types=ATTENTION_OPS, validate=False),
    }
    advanced = AdvancedQuantizationParameters(overflow_fix=OverflowFix.ENABLE)
    calibration = nncf.Dataset([feed for feed, _ in items])
    if max_change is None:
        quantized = nncf.quantize(model, calibration, advanced_parameters=advanced, **settings)
        how = "no accuracy control"
    else:
        path = ExecutionPath("openvino" if openvino_backend()[0] else "cpu", "int8")
        score = negative_absrel(path, (metadata.min_depth, metadata.max_depth))
        float_absrel = -score(model, items)[0]
        quantized = nncf.quantize_with_accuracy_control(
            model,
            calibration,
            nncf.Dataset(items),
            score,
            max_drop=max_change * float_absrel,
            drop_type=nncf.DropType.ABSOLUTE,
            advanced_quantization_parameters=advanced,
            advanced_accuracy_restorer_parameters=AdvancedAccuracyRestorerParameters(
                ranking_subset_size=count, num_ranking_workers=1
            ),
            **settings,
        )
        how = f"AbsRel within {max_change:.0%} on them, scored on {path}"
    weights = (
        f"{metadata.weights} (int8 QDQ by NNCF: per-channel conv weights, calibrated on {count} "
        f"rendered scenes at {size[0]}x{size[1]}, {how})"
    )
    source |= replace(metadata, weights=weights, quantization="int8", validation={}).to_props()
    del quantized.metadata_props[:]
    for key, value in source.items():
        entry = quantized.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(quantized, str(out))
