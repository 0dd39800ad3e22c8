"""The exported ONNX graph computes what the PyTorch network computes, at any N, H, W."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from test_golden import TOLERANCE_X_NOISE

from model_export.checkpoint import save_checkpoint
from model_export.export import main as export_main
from model_export.export import random_inputs, verify_onnx
from mvs2d_contract import ContractError
from mvs2d_contract.onnx_io import ModelMetadata
from mvs2d_contract.runtime import ExecutionPath, unavailable_reason

from fixtures import (
    GOLDEN_FILES,
    deterministic_model,
    deterministic_official_state_dict,
    golden,
    golden_inputs,
    needs_shared,
    sensitivity,
    session_feed,
)


def session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@needs_shared
@pytest.mark.parametrize(
    "name", ["golden_scannet.npz", "golden_scannet_1ref.npz", "golden_robust.npz", "golden_dtu.npz"]
)
def test_onnxruntime_matches_the_goldens(name: str, official_models) -> None:
    variant = GOLDEN_FILES[name]
    g, noise = golden(name), sensitivity()[name]
    s = session(official_models(variant))
    feed = session_feed(s, golden_inputs(g))
    outputs = dict(zip([o.name for o in s.get_outputs()], s.run(None, feed), strict=True))
    assert (
        np.abs(outputs["depth"][0, 0] - g["depth"]).max()
        <= TOLERANCE_X_NOISE * noise["noise64_full"]
    )
    if variant == "dtu":
        log_uncertainty = np.log(outputs["uncertainty"][0, 0])
        assert (
            np.abs(log_uncertainty - g["log_conf"]).max()
            <= TOLERANCE_X_NOISE * noise["noise64_logconf"]
        )


def test_one_file_serves_any_view_count_and_size(exported_models) -> None:
    model = deterministic_model("scannet")
    s = session(exported_models("scannet"))
    for references, height, width in [
        (1, 96, 128),
        (2, 96, 128),
        (6, 96, 128),
        (2, 160, 224),
        (6, 160, 224),
    ]:
        inputs = random_inputs(references, height, width, seed=references + height)
        depth, confidence = s.run(["depth", "confidence"], session_feed(s, inputs))
        with torch.inference_mode():
            expected = model(*(torch.from_numpy(x) for x in inputs))
        assert depth.shape == (1, 1, height, width)
        np.testing.assert_allclose(depth, expected["depth"].numpy(), rtol=0, atol=2e-3)
        np.testing.assert_allclose(confidence, expected["confidence"].numpy(), rtol=0, atol=1e-3)


def test_a_band_model_carries_its_offsets_and_computes_what_the_network_does(
    exported_models,
) -> None:
    """The band variant's file says which offsets its grids need; fed grids built from them, it
    gives the network's depth, and its layer2 grid has 3 samples per hypothesis."""
    model = deterministic_model("scannet_robust_band")
    path = exported_models("scannet_robust_band")
    graph = onnx.load(str(path))
    metadata = ModelMetadata.from_props({p.key: p.value for p in graph.metadata_props})
    assert metadata.sampling_offsets == ((-1.0, 0.0, 1.0), (0.0,), (0.0,))
    grid = next(i for i in graph.graph.input if i.name == "grid_layer2")
    assert grid.type.tensor_type.shape.dim[2].dim_value == 96
    s = session(path)
    for references, height, width in [(2, 96, 128), (3, 160, 224)]:
        inputs = random_inputs(references, height, width, seed=height)
        depth, logits = s.run(["depth", "matching_logits_layer2"], session_feed(s, inputs))
        with torch.inference_mode():
            expected = model(*(torch.from_numpy(x) for x in inputs))
        assert logits.shape == (1, references, 32, height // 8, width // 8)
        # Deterministic weights give depths of a few hundred here; scannet_robust without the
        # band differs from its network by the same 1e-5 of that.
        scale = np.abs(expected["depth"].numpy()).max()
        np.testing.assert_allclose(depth, expected["depth"].numpy(), rtol=0, atol=3e-5 * scale)


def test_graph_contract(exported_models) -> None:
    graph = onnx.load(str(exported_models("dtu")))
    assert graph.opset_import[0].version >= 17
    assert [i.name for i in graph.graph.input] == [
        "source",
        "references",
        "grid_layer2",
        "outside_layer2",
    ]
    assert [o.name for o in graph.graph.output] == [
        "depth",
        "confidence",
        "uncertainty",
        "matching_logits_layer2",
        "reference_keys_layer2",
    ]
    dims = {
        i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]
        for i in graph.graph.input
    }
    assert dims["references"] == ["batch", "references", 3, "height", "width"]
    assert dims["grid_layer2"] == ["batch", "references", 96, "height_8", "width_8", 2]
    assert graph.graph.input[3].type.tensor_type.elem_type == onnx.TensorProto.BOOL
    grid_samples = [n for n in graph.graph.node if n.op_type == "GridSample"]
    assert grid_samples and not [n for n in graph.graph.node if n.op_type == "Inverse"]
    metadata = ModelMetadata.from_props({p.key: p.value for p in graph.metadata_props})
    assert (
        metadata.variant,
        metadata.depth_unit,
        metadata.num_hypotheses,
        metadata.trained_views,
    ) == ("dtu", "mm", 96, 5)
    assert metadata.outputs == (
        "depth",
        "confidence",
        "uncertainty",
        "matching_logits_layer2",
        "reference_keys_layer2",
    )
    keys = next(o for o in graph.graph.output if o.name == "reference_keys_layer2")
    key_dims = [d.dim_param or d.dim_value for d in keys.type.tensor_type.shape.dim]
    assert key_dims == ["batch", "references", 32, "height_8", "width_8"]


def test_metadata_is_validated() -> None:
    good = ModelMetadata(
        "scannet",
        ("layer2",),
        0.3,
        10.1,
        "m",
        32,
        3,
        (192, 256),
        "synthetic",
        "w",
        ("depth", "confidence", "matching_logits_layer2", "reference_keys_layer2"),
        (8,),
        tuple(range(1, 33)),
        ((-1.0, 0.0, 1.0),),
    ).to_props()
    assert ModelMetadata.from_props(good).training_resolution == (192, 256)
    assert ModelMetadata.from_props(good).sampling_offsets == ((-1.0, 0.0, 1.0),)
    # A format-3 file has no sampling_offsets: every stage samples the line alone. In format 4
    # they are required.
    format3 = {k: v for k, v in good.items() if k != "sampling_offsets"} | {"format_version": "3"}
    assert ModelMetadata.from_props(format3).sampling_offsets == ((0.0,),)
    with pytest.raises(ContractError, match=r"lacks \['sampling_offsets'\]"):
        ModelMetadata.from_props({k: v for k, v in good.items() if k != "sampling_offsets"})
    for offsets in ("[[-1.0, 1.0]]", "[[0.0, 0.0]]", "[[0.0], [0.0]]"):
        with pytest.raises(ContractError, match="sampling_offsets .* one list per attention stage"):
            ModelMetadata.from_props(dict(good, sampling_offsets=offsets))
    with pytest.raises(ContractError, match=r"lacks \['variant'\]"):
        ModelMetadata.from_props({k: v for k, v in good.items() if k != "variant"})
    with pytest.raises(ContractError, match="format_version is '9'"):
        ModelMetadata.from_props(dict(good, format_version="9"))
    with pytest.raises(ContractError, match="depth_unit 'ft'"):
        ModelMetadata.from_props(dict(good, depth_unit="ft"))
    for older in ("1", "2"):  # format 2 had no reference keys to split the graph at
        with pytest.raises(ContractError, match=f"format_version is '{older}'.*re-export"):
            ModelMetadata.from_props(dict(good, format_version=older))
    with pytest.raises(ContractError, match="lists 2 hypotheses, not 32"):
        ModelMetadata.from_props(dict(good, hypotheses="[1.0, 2.0]"))
    with pytest.raises(ContractError, match="attention_strides do not match"):
        ModelMetadata.from_props(dict(good, attention_strides="8,16"))
    with pytest.raises(ContractError, match="outputs \\['depth', 'confidence'\\] do not match"):
        ModelMetadata.from_props(dict(good, outputs="depth,confidence"))
    with pytest.raises(ContractError, match="quantization 'fp8'"):
        ModelMetadata.from_props(dict(good, quantization="fp8"))


def test_verification_catches_a_wrong_graph(tmp_path: Path, exported_models) -> None:
    other = deterministic_model("scannet")
    with torch.no_grad():
        other.refine.out.bias += 1.0  # the file no longer computes this model
    with pytest.raises(RuntimeError, match="the export is wrong"):
        verify_onnx(other, exported_models("scannet"))


def test_verification_catches_a_wrong_confidence(exported_models) -> None:
    """Confidence is checked pixel by pixel: a graph with another window fails."""
    other = deterministic_model("scannet")
    other.config = replace(other.config, confidence_window=4)
    with pytest.raises(RuntimeError, match="confidence differs by more than 0.001 on"):
        verify_onnx(other, exported_models("scannet"))


@needs_shared
def test_export_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = tmp_path / "model.pth"
    torch.save(deterministic_official_state_dict("scannet"), checkpoint)
    out = tmp_path / "m.onnx"
    code = export_main(
        ["--official-checkpoint", str(checkpoint), "--variant", "scannet", "--out", str(out)]
        + ["--validation-scenes", "1"]
    )
    assert code == 0 and out.is_file()
    printed = capsys.readouterr().out
    assert "verify N=5 64x160 depth" in printed and "verified against PyTorch" in printed
    metadata = ModelMetadata.from_props(
        {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    )
    assert metadata.weights == "original MVS2D release checkpoint model.pth"
    # An official checkpoint gets its reduced precision measured and recorded like ours.
    bf16 = ExecutionPath("openvino", "bf16")
    if unavailable_reason(bf16, metadata) is None:
        record = metadata.validation["openvino/bf16"]
        assert set(record["data"]) == {
            "rendered validation scenes (1) at 480x640",
        }
        assert record["absrel_change"] == max(
            (r["absrel_change"] for r in record["data"].values()), key=abs
        )
        assert f"openvino/bf16 AbsRel {record['absrel_fp32']:.4f} (fp32)" in printed
    else:
        assert metadata.validation == {} and "openvino/bf16: not measured" in printed


def test_export_command_on_our_checkpoint(tmp_path: Path, capsys) -> None:
    checkpoint = tmp_path / "ours.safetensors"
    save_checkpoint(deterministic_model("dtu", gain=1.5), checkpoint, extra={"weights": "formula"})
    out = tmp_path / "m.onnx"
    command = ["--checkpoint", str(checkpoint), "--out", str(out), "--validation-scenes", "0"]
    assert export_main(command) == 0
    assert "verify N=2 128x96 uncertainty" in capsys.readouterr().out
    metadata = ModelMetadata.from_props(
        {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    )
    assert (metadata.weights, metadata.depth_unit, metadata.outputs) == (
        "formula",
        "mm",
        ("depth", "confidence", "uncertainty", "matching_logits_layer2", "reference_keys_layer2"),
    )


def test_an_export_stopped_in_its_validation_leaves_no_model(tmp_path: Path, capsys) -> None:
    """Validation frames whose images do not decode: exit 1 naming the file, and the exported
    file goes too (it was left unvalidated beside a traceback)."""
    checkpoint = tmp_path / "ours.safetensors"
    save_checkpoint(deterministic_model("scannet"), checkpoint)
    frames = tmp_path / "frames"
    for sub in ("rgb", "depth", "pose"):
        (frames / sub).mkdir(parents=True)
    (frames / "intrinsics.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    (frames / "depth" / "000002.png").write_bytes(b"")
    for frame in (2, 3, 4):
        (frames / "rgb" / f"{frame:06d}.jpg").write_bytes(b"not a jpeg")
        (frames / "pose" / f"{frame:06d}.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    out = tmp_path / "m.onnx"
    command = ["--checkpoint", str(checkpoint), "--out", str(out), "--validation-scenes", "0"]
    assert export_main([*command, "--validation-frames", str(frames)]) == 1
    assert not out.exists()
    err = capsys.readouterr().err
    assert f"mvs2d-export: {frames / 'rgb' / '000002.jpg'}: not an image; removed {out}" in err


def test_fp16_export_of_a_multi_stage_model_verifies(tmp_path: Path, capsys) -> None:
    """Matching logits are judged against their own size, not the depth range: with fp16-stored
    weights the deterministic multi-stage model's layer-4 logits (up to ~2.5e4) differ by ~0.01,
    which was 1.4e-3 of its 9.8 m depth range and failed a correct export."""
    checkpoint = tmp_path / "robust.safetensors"
    save_checkpoint(deterministic_model("scannet_robust"), checkpoint, extra={"weights": "formula"})
    out = tmp_path / "m.onnx"
    command = ["--checkpoint", str(checkpoint), "--out", str(out), "--validation-scenes", "0"]
    assert export_main(command + ["--fp16-weights"]) == 0
    printed = capsys.readouterr().out
    line = next(x for x in printed.splitlines() if "N=5 64x160 matching_logits_layer4" in x)
    assert float(line.split("(")[1].split(" of ")[0]) < 1e-3
    assert "verified against PyTorch" in printed


def test_the_bundled_model_is_the_export_of_the_bundled_checkpoint() -> None:
    """The service's default model: fp16-stored weights (half the file), computing in fp32 what
    the committed fp16 checkpoint computes; its metadata says what it was trained on."""
    from model_export import load_checkpoint
    from service.engine import DepthEngine, EngineOptions
    from service.settings import BUNDLED_MODEL

    checkpoint = (
        Path(__file__).resolve().parents[1]
        / "checkpoints"
        / "mvs2d_scannet_synthetic.fp16.safetensors"
    )
    model = load_checkpoint(checkpoint)
    assert verify_onnx(model, BUNDLED_MODEL) < 1e-4
    graph = onnx.load(str(BUNDLED_MODEL))
    assert any(t.data_type == onnx.TensorProto.FLOAT16 for t in graph.graph.initializer)
    engine = DepthEngine(BUNDLED_MODEL, EngineOptions(warmup=False))
    assert engine.metadata.training_resolution == model.config.training_resolution == (192, 256)
    assert (
        "synthetic" in engine.metadata.training_data and "from scratch" in engine.metadata.weights
    )
