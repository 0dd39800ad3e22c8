"""The int8 twin keeps the contract and quantises the convolutions (NNCF without accuracy
control here: the control's minutes of re-scoring are NNCF's own algorithm)."""

from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export.quantize import quantize_int8
from mvs2d_contract.runtime import PathUnavailable
from service.engine import DepthEngine, EngineOptions

from fixtures import example_query


def test_int8_twin(tmp_path: Path, exported_models) -> None:
    out = tmp_path / "int8.onnx"
    quantize_int8(exported_models("scannet"), out, (64, 96), count=2, max_change=None)
    graph = onnx.load(str(out))
    ops = {n.op_type for n in graph.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
    int8_weights = [t for t in graph.graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert len(int8_weights) > 50  # every convolution's weights are stored as int8
    # Unvalidated, the twin is served only when int8 is asked for by name.
    with pytest.raises(PathUnavailable, match="cpu/int8: not validated for this model"):
        DepthEngine(out, EngineOptions(warmup=False))
    with pytest.raises(PathUnavailable, match="the model file is an int8 .QDQ. model"):
        DepthEngine(out, EngineOptions(warmup=False, precision="fp32"))
    with pytest.raises(PathUnavailable, match="the model file is a float model"):
        DepthEngine(exported_models("scannet"), EngineOptions(warmup=False, precision="int8"))
    engine = DepthEngine(out, EngineOptions(warmup=False, provider="cpu", precision="int8"))
    assert "int8 QDQ" in engine.metadata.weights and engine.metadata.variant == "scannet"
    assert engine.metadata.quantization == "int8" and engine.path_name == "cpu/int8"
    assert "cpu/int8 is served as asked: not validated for this model" in engine.choice.reason
    result = engine.estimate(example_query(working_resolution=(96, 128)))
    assert result.depth.shape == (480, 640) and np.isfinite(result.depth).all()
    assert out.stat().st_size < 0.4 * exported_models("scannet").stat().st_size
