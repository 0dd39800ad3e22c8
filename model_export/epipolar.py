"""Epipolar sampling in torch: bilinear samples of reference maps along the contract's grids.

Where each source pixel lands in each reference (the grid and its outside mask) is computed once,
in float64 numpy, by ``mvs2d_contract.sampling``; this module only reads the maps there, with the
release's conventions (bilinear, zero padding, ``align_corners=True``).
"""

import torch
import torch.nn.functional as F

from mvs2d_contract.sampling import project_to_references


def sample_references(features: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples (zero padding, ``align_corners=True``) of reference maps along ``grid``.

    Args:
        features: [B, N, C, h', w'] reference feature maps (or images).
        grid: [B, N, D, h, w, 2] (``mvs2d_contract.sampling``; float32 or float64).
    Returns:
        [B, N, C, D, h, w]. The depth axis is folded into the height so GridSample stays 4-D.
    """
    batch, views, channels = features.shape[0], features.shape[1], features.shape[2]
    num_depths, height, width = grid.shape[2], grid.shape[3], grid.shape[4]
    sampled = F.grid_sample(
        features.flatten(0, 1),
        grid.reshape(batch * views, num_depths * height, width, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )  # [B*N, C, D*h, w]
    return sampled.reshape(batch, views, channels, num_depths, height, width)


def warp_references(
    references: torch.Tensor,
    intrinsics: torch.Tensor,
    ref_from_source: torch.Tensor,
    depth: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every reference image seen from the source camera at ``depth`` (full resolution).

    Args:
        references: [B, N, C, H, W]; intrinsics: [B, N+1, 3, 3] pixels, source first;
        ref_from_source: [B, N, 4, 4]; depth: [B, 1, H, W] z-depth per source pixel, or
        [1, 1, 1, 1] one plane.
    Returns:
        warped [B, N, C, H, W] (dtype of ``references``) and outside [B, N, H, W] bool.
    """
    size = tuple(references.shape[-2:])
    k = intrinsics.detach().cpu().double().numpy()
    grid, outside = project_to_references(
        k[:, 0],
        k[:, 1:],
        ref_from_source.detach().cpu().double().numpy(),
        depth.detach().cpu().double().numpy(),
        size,
        size,
    )
    device = references.device
    grid_t = torch.from_numpy(grid).to(device=device, dtype=references.dtype)
    warped = sample_references(references, grid_t)[:, :, :, 0]
    return warped, torch.from_numpy(outside[:, :, 0]).to(device)
