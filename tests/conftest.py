import pytest
import torch

from fixtures import SHARED


def pytest_configure(config: pytest.Config) -> None:
    # The golden comparisons are at float32-noise level: no TF32 or reduced-precision kernels.
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    if not SHARED.is_dir():
        raise pytest.UsageError(f"the shared fixtures are not at {SHARED} (set MVS2D_SHARED)")


@pytest.fixture(scope="session")
def exported_models(tmp_path_factory: pytest.TempPathFactory):
    """``exported_models(variant)`` -> path of the deterministic official-layout model as ONNX,
    exported once per test session."""
    from model_export import load_official_checkpoint
    from model_export.export import export_onnx, model_metadata

    from fixtures import deterministic_official_state_dict

    folder = tmp_path_factory.mktemp("onnx")
    cache = {}

    def get(variant: str):
        if variant not in cache:
            model = load_official_checkpoint(deterministic_official_state_dict(variant), variant)
            path = folder / f"{variant}.onnx"
            export_onnx(
                model,
                path,
                model_metadata(model, "none (deterministic test weights)", "fixture formula"),
            )
            cache[variant] = path
        return cache[variant]

    return get
