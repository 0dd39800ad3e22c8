"""An int8 engine: static QDQ quantisation of the convolutions, per-channel int8 weights and
uint8 activations, calibrated on rendered scenes (onnxruntime.quantization).

``mvs2d-export --int8`` writes the twin and records its measured accuracy in it
(``model_export.validation``); docs/engine.md has the numbers for the bundled model.
"""

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from model_export.data.synthetic import SyntheticDataset
from model_export.inputs import network_inputs
from mvs2d_contract.onnx_io import ModelMetadata, graph_feed

CALIBRATION_SEED_OFFSET = 800_000_000
"""Calibration scenes: seeds apart from training, validation and the test split."""


class SyntheticCalibration(CalibrationDataReader):
    """``count`` rendered scenes at ``size`` (H, W) as onnxruntime feeds."""

    def __init__(
        self, metadata: ModelMetadata, size: tuple[int, int], count: int, views: int = 3
    ) -> None:
        feeds = []
        for sample in SyntheticDataset("train", count, views, size, offset=CALIBRATION_SEED_OFFSET):
            inputs = network_inputs(
                sample["images"][None], sample["intrinsics"][None], sample["world_to_camera"][None]
            )
            feeds.append(graph_feed(metadata, *(np.ascontiguousarray(t.numpy()) for t in inputs)))
        self.feeds = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self.feeds, None)


def quantize_int8(fp32_model: Path, out: Path, size: tuple[int, int], count: int = 16) -> None:
    """Write the int8 twin of ``fp32_model`` to ``out``, keeping its metadata (its ``weights``
    entry says it was quantised, its ``quantization`` is ``int8``, and it holds no validation
    until :mod:`model_export.validation` measures it)."""
    source = {
        p.key: p.value for p in onnx.load(str(fp32_model), load_external_data=False).metadata_props
    }
    metadata = ModelMetadata.from_props(source)
    with tempfile.TemporaryDirectory() as folder:
        prepared = Path(folder) / "prepared.onnx"
        quant_pre_process(str(fp32_model), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared),
            str(out),
            SyntheticCalibration(metadata, size, count),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            op_types_to_quantize=["Conv"],
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
        )
    weights = f"{metadata.weights} (int8 QDQ: per-channel conv weights, calibrated on {count} rendered scenes)"
    source |= replace(metadata, weights=weights, quantization="int8", validation={}).to_props()
    model = onnx.load(str(out))
    del model.metadata_props[:]
    for key, value in source.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(out))
