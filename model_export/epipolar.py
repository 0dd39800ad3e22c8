"""Epipolar sampling: where each source pixel lands in a reference view at each depth.

Conventions (the original MVS2D release, which its weights were trained with):
- pixel (x, y) is the centre of column x, row y; intrinsics at feature stride s are K with its
  first two rows divided by s (no half-pixel shift);
- sample positions are normalised with ``align_corners=True``: x_n = x / ((w - 1) / 2) - 1;
- a position outside [-1, 1] on an axis is moved to 2 on that axis (so bilinear sampling with zero
  padding reads zeros), and the hypothesis is flagged ``outside``; so is a point at or behind the
  reference camera (z <= 0).
All functions are pure, batch over views, keep shapes dynamic and export to ONNX (no inverse op).
"""

import torch
import torch.nn.functional as F

_MIN_ABS_Z = 1e-6
"""|z| below this is replaced by it before dividing (the point is flagged outside anyway)."""


def invert_intrinsics(k: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of pinhole K [..., 3, 3] = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].

    Assumes K has that form (the geometry contract refuses any other).
    """
    fx, s, cx = k[..., 0, 0], k[..., 0, 1], k[..., 0, 2]
    fy, cy = k[..., 1, 1], k[..., 1, 2]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = (
        torch.stack([1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], dim=-1),
        torch.stack([zero, 1 / fy, -cy / fy], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    )
    return torch.stack(rows, dim=-2)


def intrinsics_at_stride(k: torch.Tensor, stride: int) -> torch.Tensor:
    """K [..., 3, 3] of an image, as seen by a feature map at ``stride``: rows 0 and 1 divided."""
    scale = k.new_tensor([[1.0 / stride], [1.0 / stride], [1.0]])
    return k * scale


def project_to_references(
    k_source: torch.Tensor,
    k_references: torch.Tensor,
    ref_from_source: torch.Tensor,
    depths: torch.Tensor,
    source_size: tuple[int, int],
    reference_size: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised sample positions of source pixels, lifted to ``depths``, in every reference view.

    Args:
        k_source: [B, 3, 3] source intrinsics at the source map's resolution.
        k_references: [B, N, 3, 3] reference intrinsics at the reference maps' resolution.
        ref_from_source: [B, N, 4, 4] rigid transforms, source camera -> reference camera.
        depths: [B, D, h, w] z-depths per source pixel, or [1, D, 1, 1] hypotheses for all.
        source_size: (h, w) of the source map.
        reference_size: (h', w') of the reference maps.
    Returns:
        grid [B, N, D, h, w, 2] (x, y in [-1, 1] inside, 2 on an axis outside) and
        outside [B, N, D, h, w] bool.
    """
    height, width = source_size
    ref_height, ref_width = reference_size
    batch, views = k_references.shape[0], k_references.shape[1]
    ys = torch.arange(height, dtype=k_source.dtype, device=k_source.device)
    xs = torch.arange(width, dtype=k_source.dtype, device=k_source.device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    pixels = torch.stack(
        [grid_x.reshape(-1), grid_y.reshape(-1), torch.ones_like(grid_x).reshape(-1)]
    )

    rotation = ref_from_source[..., :3, :3]
    translation = ref_from_source[..., :3, 3:4]
    rays = (
        k_references @ rotation @ invert_intrinsics(k_source).unsqueeze(1) @ pixels
    )  # [B, N, 3, hw]
    offset = k_references @ translation  # [B, N, 3, 1]
    depth = depths.flatten(2).unsqueeze(1).unsqueeze(1)  # [B|1, 1, 1, D, hw|1]
    points = rays.unsqueeze(3) * depth + offset.unsqueeze(3)  # [B, N, 3, D, hw]

    z = points[:, :, 2]
    safe_z = torch.where(z.abs() < _MIN_ABS_Z, torch.full_like(z, _MIN_ABS_Z), z)
    x_norm = points[:, :, 0] / safe_z / ((ref_width - 1) / 2) - 1
    y_norm = points[:, :, 1] / safe_z / ((ref_height - 1) / 2) - 1
    x_out = (x_norm > 1) | (x_norm < -1)
    y_out = (y_norm > 1) | (y_norm < -1)
    x_norm = torch.where(x_out, torch.full_like(x_norm, 2.0), x_norm)
    y_norm = torch.where(y_out, torch.full_like(y_norm, 2.0), y_norm)
    outside = x_out | y_out | (z <= 0)
    num_depths = points.shape[3]
    grid = torch.stack([x_norm, y_norm], dim=-1).reshape(batch, views, num_depths, height, width, 2)
    return grid, outside.reshape(batch, views, num_depths, height, width)


def sample_references(features: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples (zero padding, ``align_corners=True``) of reference maps along ``grid``.

    Args:
        features: [B, N, C, h', w'] reference feature maps (or images).
        grid: [B, N, D, h, w, 2] from :func:`project_to_references`.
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
