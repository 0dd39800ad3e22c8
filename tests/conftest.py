import pytest
import torch

from fixtures import SHARED


def pytest_configure(config: pytest.Config) -> None:
    # The golden comparisons are at float32-noise level: no TF32 or reduced-precision kernels.
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    if not SHARED.is_dir():
        raise pytest.UsageError(f"the shared fixtures are not at {SHARED} (set MVS2D_SHARED)")
