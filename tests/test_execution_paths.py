"""Every execution path this machine has reproduces the goldens, and ``auto`` picks only what is
exact or validated for the model."""

from pathlib import Path

import numpy as np
import pytest
from test_golden import TOLERANCE_X_NOISE

from model_export.validation import write_metadata
from mvs2d_contract import openvino_runtime
from mvs2d_contract.onnx_io import ModelMetadata, read_metadata
from mvs2d_contract.runtime import (
    MAX_ABSREL_CHANGE,
    OPENVINO_HINTS,
    ExecutionPath,
    PathUnavailable,
    choose_path,
    create_session,
    openvino_has_bf16,
    session_options,
    unavailable_reason,
)
from service.engine import DepthEngine, EngineOptions

from fixtures import GOLDEN_FILES, golden, golden_inputs, needs_shared, network_feed, sensitivity

FLOAT_PATHS = [
    ExecutionPath("cpu", "fp32"),
    ExecutionPath("openvino", "fp32"),
    ExecutionPath("openvino", "bf16"),
]
BF16_MEDIAN_X_SPREAD = 0.05
"""bf16 keeps 8 significant bits, so it cannot meet the float32-noise bound. The goldens' weights
are untrained formulas (gain 2.2) that amplify every rounding (depth spans -6..10 m on ScanNet
frames): bf16 moves them by a median of 2-4% of the golden depth's standard deviation. The bound
is 5% of it, on the median: it catches a graph that computes something else, not a small
accuracy loss. The accuracy claim for bf16 is made on trained weights (the bundled model's
AbsRel below, and the validation ``mvs2d-export`` records)."""


def _float_metadata(exported_models) -> ModelMetadata:
    return read_metadata(exported_models("scannet"))


def _skip_unless_available(path: ExecutionPath, metadata: ModelMetadata) -> None:
    reason = unavailable_reason(path, metadata)
    if reason is not None:
        pytest.skip(f"{path} cannot run here: {reason}")


def _assert_reproduces_golden(session, name: str, metadata: ModelMetadata, precision: str) -> None:
    """``session``'s depth on golden ``name``'s inputs: fp32 within today's tolerance, bf16
    within :data:`BF16_MEDIAN_X_SPREAD`."""
    g, noise = golden(name), sensitivity()[name]
    depth = session.run(["depth"], network_feed(metadata, golden_inputs(g)))[0][0, 0]
    if precision == "fp32":
        assert np.abs(depth - g["depth"]).max() <= TOLERANCE_X_NOISE * noise["noise64_full"]
    else:
        median = np.median(np.abs(depth - g["depth"]))
        assert median <= BF16_MEDIAN_X_SPREAD * noise["full_std"], median


@needs_shared
@pytest.mark.parametrize("path", FLOAT_PATHS, ids=str)
@pytest.mark.parametrize("name", sorted(GOLDEN_FILES))
def test_every_path_reproduces_the_goldens(name: str, path: ExecutionPath, official_models) -> None:
    model = official_models(GOLDEN_FILES[name])
    metadata = read_metadata(model)
    _skip_unless_available(path, metadata)
    session = create_session(str(model), path, session_options(path, 0))
    _assert_reproduces_golden(session, name, metadata, path.precision)


@needs_shared
@pytest.mark.parametrize("name", sorted(GOLDEN_FILES))
def test_openvinos_own_runtime_reproduces_the_goldens(name: str, official_models) -> None:
    """The ``openvino`` provider's second backend, on every machine that has it (it serves only
    where the onnxruntime plugin offers no device, e.g. on AMD CPUs)."""
    if openvino_runtime.cpu_core()[0] is None:
        pytest.skip(openvino_runtime.cpu_core()[1])
    model = official_models(GOLDEN_FILES[name])
    precisions = ["fp32", "bf16"] if openvino_has_bf16() else ["fp32"]
    for precision in precisions:
        config = {"INFERENCE_PRECISION_HINT": OPENVINO_HINTS[precision]}
        session = openvino_runtime.OpenVINOSession(str(model), config)
        _assert_reproduces_golden(session, name, read_metadata(model), precision)


@pytest.mark.parametrize("path", FLOAT_PATHS[1:], ids=str)
def test_a_band_model_runs_on_every_path_as_on_the_cpu_provider(
    path: ExecutionPath, exported_models
) -> None:
    """The band's join (``model_export.attention.join_band``) compiles on OpenVINO too and
    computes what the CPU provider does: fp32 within 1e-4 of the depth's spread (deterministic
    weights give depths of a few hundred), bf16 within :data:`BF16_MEDIAN_X_SPREAD` on the median."""
    from model_export.export import random_inputs

    model = exported_models("scannet_robust_band")
    metadata = read_metadata(model)
    _skip_unless_available(path, metadata)
    feed = network_feed(metadata, random_inputs(2, 96, 128, seed=7))
    cpu = create_session(str(model), FLOAT_PATHS[0], session_options(FLOAT_PATHS[0], 0))
    expected = cpu.run(["depth"], feed)[0]
    depth = create_session(str(model), path, session_options(path, 0)).run(["depth"], feed)[0]
    spread = expected.std()
    if path.precision == "fp32":
        assert np.abs(depth - expected).max() <= 1e-4 * spread
    else:
        assert np.median(np.abs(depth - expected)) <= BF16_MEDIAN_X_SPREAD * spread


def test_bf16_keeps_the_bundled_models_accuracy() -> None:
    """The trained model on the sample scene: bf16 AbsRel within 1% of fp32 (the geometry is
    computed in float64 outside the graph; in-graph bf16 geometry lost ~37% here)."""
    from model_export.metrics import depth_metrics
    from service.settings import BUNDLED_MODEL

    from fixtures import example_query, example_views

    bf16 = EngineOptions(warmup=False, provider="openvino", precision="bf16")
    fp32 = EngineOptions(warmup=False, provider="cpu", precision="fp32")
    engines = {}
    for name, options in (("fp32", fp32), ("bf16", bf16)):
        try:
            engines[name] = DepthEngine(BUNDLED_MODEL, options)
        except PathUnavailable as err:
            pytest.skip(f"openvino/bf16 cannot run here: {err}")
    truth = example_views()["depth"]
    absrel = {
        name: depth_metrics(engine.estimate(example_query()).depth, truth, 0.3, 10.1)["abs_rel"]
        for name, engine in engines.items()
    }
    assert abs(absrel["bf16"] / absrel["fp32"] - 1) <= MAX_ABSREL_CHANGE, absrel


def _with_validation(source: Path, folder: Path, change: float) -> Path:
    """A copy of ``source`` whose metadata records openvino/bf16 at ``change``."""
    out = folder / f"validated_{change}.onnx"
    out.write_bytes(source.read_bytes())
    record = {"absrel_fp32": 0.1, "absrel": 0.1 * (1 + change), "absrel_change": change}
    write_metadata(
        out, validation={"openvino/bf16": {**record, "data": {}, "cpu": "test", "date": "-"}}
    )
    return out


def test_auto_takes_reduced_precision_only_where_validated(exported_models, tmp_path) -> None:
    plain = DepthEngine(exported_models("scannet"), EngineOptions(warmup=False))
    assert plain.metadata.validation == {}
    assert plain.choice.path.precision == "fp32" and plain.choice.validation is None
    too_far = _with_validation(exported_models("scannet"), tmp_path, 2 * MAX_ABSREL_CHANGE)
    rejected = DepthEngine(too_far, EngineOptions(warmup=False)).choice
    assert rejected.path.precision == "fp32"
    within = _with_validation(exported_models("scannet"), tmp_path, 0.5 * MAX_ABSREL_CHANGE)
    engine = DepthEngine(within, EngineOptions(warmup=False))
    bf16 = ExecutionPath("openvino", "bf16")
    _skip_unless_available(bf16, engine.metadata)
    assert "openvino/bf16: not validated for this model" in plain.choice.reason
    assert "openvino/bf16: recorded AbsRel change +2.00% exceeds 1%" in rejected.reason
    assert engine.choice.path == bf16 and engine.choice.validation["absrel_change"] == 0.005
    assert choose_path(engine.metadata, "auto", "fp32").path == ExecutionPath("openvino", "fp32")


def test_explicit_paths_that_cannot_be_had_stop_the_server(exported_models) -> None:
    """Exit 2 with the reason, never a silent fallback; a missing OpenVINO (the onnxruntime
    plugin and OpenVINO's own runtime) is hidden from a real ``mvs2d-serve`` process by making
    their imports fail."""
    import subprocess
    import sys

    hide_openvino = "import sys; sys.modules['onnxruntime_ep_openvino'] = None; sys.modules['openvino'] = None; "
    serve = "from service.cli import main; sys.exit(main(sys.argv[1:]))"
    model = str(exported_models("scannet"))
    cases = [
        (hide_openvino, ["--provider", "openvino"], "OpenVINO's runtime is not installed"),
        ("import sys; ", ["--provider", "cpu", "--precision", "bf16"], "bf16 runs on the openvino"),
        ("import sys; ", ["--precision", "int8"], "the model file is a float model"),
    ]
    for prelude, flags, message in cases:
        done = subprocess.run(
            [sys.executable, "-c", prelude + serve, "--model", model, "--port", "1", *flags],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 2, done.stderr
        assert message in done.stderr


def test_the_compile_cache_is_written_and_reused(exported_models, tmp_path) -> None:
    """``cache_dir`` holds OpenVINO's compiled model after the first load; a second engine loads
    from it (the folder gains nothing)."""
    model = exported_models("scannet")
    options = EngineOptions(
        warmup=False, provider="openvino", precision="fp32", cache_dir=str(tmp_path)
    )
    _skip_unless_available(ExecutionPath("openvino", "fp32"), _float_metadata(exported_models))
    DepthEngine(model, options)
    cached = sorted(p.name for p in tmp_path.iterdir())
    assert cached, "OpenVINO wrote no compiled model"
    DepthEngine(model, options)
    assert sorted(p.name for p in tmp_path.iterdir()) == cached


def test_a_default_resolution_measured_on_another_path_is_flagged(
    exported_models, tmp_path
) -> None:
    """The recorded default keeps its latency only on the path it was measured on; served on
    another one, the engine says so (``mvs2d-serve`` logs it as a warning)."""
    out = tmp_path / "chosen.onnx"
    out.write_bytes(exported_models("scannet").read_bytes())
    choice = {
        "chosen": [64, 96],
        "candidates": {"64x96": {"absrel": 0.1, "data": {}, "seconds": 0.0123}},
        "cpu": "test CPU",
        "date": "-",
        "path": "openvino/bf16",
        "rule": "test",
    }
    write_metadata(out, working_resolution=choice)
    cpu = DepthEngine(out, EngineOptions(warmup=False, provider="cpu", precision="fp32"))
    assert cpu.default_resolution_caveat == (
        "the default working resolution 64x96 was chosen on openvino/bf16 (0.012 s for a "
        "640x480, 2-reference request, test CPU); this server runs cpu/fp32, which may be "
        "slower: requests that need speed can ask for a smaller working_resolution"
    )
    write_metadata(out, working_resolution={**choice, "path": "cpu/fp32"})
    same = DepthEngine(out, EngineOptions(warmup=False, provider="cpu", precision="fp32"))
    assert same.default_resolution_caveat is None
    unmeasured = DepthEngine(exported_models("scannet"), EngineOptions(warmup=False))
    assert unmeasured.default_resolution_caveat is None
