import pytest
import torch


def pytest_configure(config: pytest.Config) -> None:
    # The golden comparisons are at float32-noise level: no TF32 or reduced-precision kernels.
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False


def _exporter(tmp_path_factory: pytest.TempPathFactory, build, weights: str):
    """``get(variant)`` -> path of ``build(variant)`` exported to ONNX, once per test session."""
    from model_export.export import export_onnx, model_metadata

    folder = tmp_path_factory.mktemp("onnx")
    cache = {}

    def get(variant: str):
        if variant not in cache:
            model = build(variant)
            path = folder / f"{variant}.onnx"
            export_onnx(
                model, path, model_metadata(model, "none (deterministic test weights)", weights)
            )
            cache[variant] = path
        return cache[variant]

    return get


@pytest.fixture(scope="session")
def exported_models(tmp_path_factory: pytest.TempPathFactory):
    """``exported_models(variant)`` -> ONNX path of our network with deterministic weights
    (no external fixture needed)."""
    from fixtures import deterministic_model

    return _exporter(tmp_path_factory, deterministic_model, "fixture formula, our layout")


@pytest.fixture(scope="session")
def official_models(tmp_path_factory: pytest.TempPathFactory):
    """``official_models(variant)`` -> ONNX path of the golden fixtures' deterministic weights in
    the official layout (needs the external fixtures: use with ``needs_shared``)."""
    from model_export import load_official_checkpoint

    from fixtures import deterministic_official_state_dict

    def build(variant: str):
        return load_official_checkpoint(deterministic_official_state_dict(variant), variant)

    return _exporter(tmp_path_factory, build, "fixture formula")
