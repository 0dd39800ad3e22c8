"""From rendered or loaded samples to the network's inputs."""

import numpy as np
import torch

from mvs2d_contract import ref_from_source


def network_inputs(
    images: torch.Tensor, intrinsics: torch.Tensor, world_to_camera: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split a batch of view groups into the network's four inputs.

    Args:
        images: [B, V, 3, H, W] (source first); intrinsics: [B, V, 3, 3];
        world_to_camera: [B, V, 4, 4] (float64 preferred: relative poses are taken in float64).
    Returns:
        (source [B, 3, H, W], references [B, V-1, 3, H, W], intrinsics [B, V, 3, 3] float32,
        ref_from_source [B, V-1, 4, 4] float32).
    """
    extrinsics = world_to_camera.detach().cpu().numpy().astype(np.float64)
    relative = np.stack([ref_from_source(e) for e in extrinsics]).astype(np.float32)
    device = images.device
    return (
        images[:, 0],
        images[:, 1:],
        intrinsics.float().to(device),
        torch.from_numpy(relative).to(device),
    )
