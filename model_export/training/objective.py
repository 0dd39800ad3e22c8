"""What training optimises: colour and pose augmentation of a batch, and the depth loss."""

import numpy as np
import torch

from model_export.data.pose_noise import perturb_references
from model_export.mvs2d import MVS2D

CONFIDENCE_CLAMP = {"dtu": (0.01, 50.0)}
"""Per variant, the range the Laplacian scale b is clamped to (the original's min/max_conf)."""
DEFAULT_CONFIDENCE_CLAMP = (2e-4, 3.0)


def colour_augment(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Brightness, contrast and saturation jitter, one draw per sample for all its views.

    images: [B, V, 3, H, W] in [0, 1].
    """
    batch = images.shape[0]
    draw = lambda low, high: low + (high - low) * torch.rand(batch, 1, 1, 1, 1, generator=generator)  # noqa: E731
    brightness, contrast, saturation = draw(0.8, 1.2), draw(0.8, 1.2), draw(0.8, 1.2)
    images = images * brightness
    mean = images.mean(dim=(2, 3, 4), keepdim=True)
    images = (images - mean) * contrast + mean
    grey = images.mean(dim=2, keepdim=True)
    return ((images - grey) * saturation + grey).clamp(0, 1)


def pose_augment(
    world_to_camera: torch.Tensor, degrees: float, metres: float, seed: int
) -> torch.Tensor:
    """Each sample's references perturbed by uniform magnitudes up to (``degrees``, ``metres``)
    in random directions (the paper's robust training); the source is kept.

    world_to_camera: [B, V, 4, 4] float64; returns the same shape and dtype.
    """
    if degrees == 0 and metres == 0:
        return world_to_camera
    rng = np.random.default_rng(seed)
    noisy = [
        perturb_references(poses.numpy(), rng.uniform(0, degrees), rng.uniform(0, metres), rng)
        for poses in world_to_camera.cpu()
    ]
    return torch.from_numpy(np.stack(noisy)).to(world_to_camera.dtype)


def depth_loss(
    outputs: dict[str, torch.Tensor], target: torch.Tensor, model: MVS2D, kind: str = "l1"
) -> torch.Tensor:
    """The mean error over pixels whose ground truth is in the depth range: ``kind`` ``l1``
    |d - gt| (Laplacian, with the confidence head) or ``relative`` |d - gt| / gt
    (``TrainConfig.depth_loss``).

    target: [B, 1, H, W] in the model's depth unit (0 = no ground truth).
    """
    config = model.config
    valid = (target >= config.min_depth) & (target <= config.max_depth)
    depth = outputs["depth"].float()
    error = (depth - target).abs()
    if kind == "relative":
        error = error / torch.where(valid, target, 1.0)
    if config.confidence_head:
        low, high = CONFIDENCE_CLAMP.get(config.variant, DEFAULT_CONFIDENCE_CLAMP)
        scale = outputs["log_uncertainty"].float().exp().clamp(low, high)
        error = error / scale + scale.log()
    return (error * valid).sum() / valid.sum().clamp_min(1)
