"""The pose convention holds end to end on real frames, through the network's own sampling code."""

import numpy as np
import pytest
import torch

from model_export.epipolar import warp_references
from mvs2d_contract import ref_from_source, to_world_to_camera

from fixtures import needs_shared, scannet_frames

pytestmark = needs_shared


def photometric_error(frames: dict, convention: str, depth: np.ndarray) -> np.ndarray:
    """Mean |source - warped reference| (0-255, RGB) per reference over valid, inside pixels."""
    images = torch.from_numpy(frames["images"]).permute(0, 3, 1, 2).double()  # [V, 3, H, W]
    views, _, height, width = images.shape
    relative = ref_from_source(to_world_to_camera(frames["poses"], convention))
    k = torch.from_numpy(np.repeat(frames["K"][None], views, axis=0))
    warped, outside = warp_references(
        images[None, 1:],
        k[None],
        torch.from_numpy(relative)[None],
        torch.from_numpy(depth)[None, None],
    )
    warped = warped[0]  # [N, 3, H, W]
    valid = (torch.from_numpy(frames["depth"]) > 0) & ~outside[0]  # [N, H, W]
    error = (warped - images[:1]).abs().mean(1)
    return np.array([error[i][valid[i]].mean().item() for i in range(views - 1)])


@pytest.fixture(scope="module")
def frames() -> dict:
    return scannet_frames()


def test_world_to_camera_files_warp_consistently(frames: dict) -> None:
    gt = photometric_error(frames, "world_to_camera", frames["depth"])
    wrong_convention = photometric_error(frames, "camera_to_world", frames["depth"])
    constant = photometric_error(frames, "world_to_camera", np.full_like(frames["depth"], 2.0))
    # Fixture facts for these frames: about 4.6 and 4.0 under the right convention.
    assert np.all(gt < 6.0)
    assert np.all(gt < 0.5 * wrong_convention)
    assert np.all(gt < 0.8 * constant)


def test_camera_to_world_input_is_the_same_geometry(frames: dict) -> None:
    inverted = dict(frames, poses=np.linalg.inv(frames["poses"]))
    direct = photometric_error(frames, "world_to_camera", frames["depth"])
    via_c2w = photometric_error(inverted, "camera_to_world", frames["depth"])
    np.testing.assert_allclose(via_c2w, direct, rtol=1e-9)
