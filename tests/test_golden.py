"""Golden equality with the official release (deterministic weights, real ScanNet frames)."""

import numpy as np
import pytest
import torch

from model_export import load_official_checkpoint

from fixtures import (
    GOLDEN_FILES,
    deterministic_official_state_dict,
    golden,
    golden_inputs,
    needs_shared,
    sensitivity,
)

pytestmark = needs_shared

TOLERANCE_X_NOISE = 50


@pytest.mark.parametrize("name", sorted(GOLDEN_FILES))
def test_matches_official_outputs(name: str) -> None:
    variant = GOLDEN_FILES[name]
    g = golden(name)
    noise = sensitivity()[name]
    model = load_official_checkpoint(deterministic_official_state_dict(variant), variant)
    with torch.inference_mode():
        out = model(*golden_inputs(g))
    depth = out["depth"][0, 0].numpy()
    coarse = out["depth_coarse"][0, 0].numpy()
    assert np.abs(depth - g["depth"]).max() <= TOLERANCE_X_NOISE * noise["noise64_full"]
    assert np.abs(coarse - g["depth_quarter"]).max() <= TOLERANCE_X_NOISE * noise["noise64_quarter"]
    confidence = out["confidence"].numpy()
    assert confidence.min() >= 0 and confidence.max() <= 1 + 1e-6
    if "log_conf" in g:
        log_uncertainty = out["log_uncertainty"][0, 0].numpy()
        assert (
            np.abs(log_uncertainty - g["log_conf"]).max()
            <= TOLERANCE_X_NOISE * noise["noise64_logconf"]
        )
        assert torch.allclose(out["uncertainty"], out["log_uncertainty"].exp())
    else:
        assert "uncertainty" not in out


def test_one_reference_uses_view_count_rescaling() -> None:
    """Without the (trained - 1) / N rescale the 1-reference golden moves by ~0.26 m."""
    g = golden("golden_scannet_1ref.npz")
    model = load_official_checkpoint(deterministic_official_state_dict("scannet"), "scannet")
    with torch.inference_mode():
        rescaled = model(*golden_inputs(g))["depth"][0, 0].numpy()
        model.attention["layer2"].trained_views = 2
        plain = model(*golden_inputs(g))["depth"][0, 0].numpy()
    assert np.abs(rescaled - g["depth"]).max() < 2e-3
    assert np.abs(plain - g["depth"]).max() > 0.1
