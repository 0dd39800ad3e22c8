"""Epipolar sampling grids, in float64 numpy: where each source pixel lands in each reference.

This is the one definition of MVS2D's epipolar geometry. Training (``model_export``) and serving
(``service.engine``) both call it, and the ONNX graph takes its output as inputs, so no reduced
precision inside the graph can touch it (in bf16 the small baseline term is lost against the
rotation term, and at stride 8 a whole epipolar line is under 2 pixels long).

Conventions (those of the original MVS2D release, which its weights were trained with):
- pixel (x, y) is the centre of column x, row y; intrinsics at feature stride s are K with its
  first two rows divided by s (no half-pixel shift);
- sample positions are normalised with ``align_corners=True``: x_n = x / ((w - 1) / 2) - 1;
- a position outside [-1, 1] on an axis is moved to 2 on that axis (so bilinear sampling with zero
  padding reads zeros), and the hypothesis is flagged ``outside``; so is a point at or behind the
  reference camera (z <= 0). The test is made in float64: a point exactly on an image edge is
  inside (the release's float32 maths flags some of those outside; the goldens hold either way).
"""

import numpy as np

MIN_ABS_Z = 1e-6
"""|z| below this is replaced by it before dividing (the point is flagged outside anyway)."""


def intrinsics_at_stride(k: np.ndarray, stride: int) -> np.ndarray:
    """K [..., 3, 3] of an image, as seen by a feature map at ``stride``: rows 0 and 1 divided."""
    return np.asarray(k, dtype=np.float64) * np.array([[1.0 / stride], [1.0 / stride], [1.0]])


def project_to_references(
    k_source: np.ndarray,
    k_references: np.ndarray,
    ref_from_source: np.ndarray,
    depths: np.ndarray,
    source_size: tuple[int, int],
    reference_size: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised sample positions of source pixels, lifted to ``depths``, in every reference view.

    Args:
        k_source: [B, 3, 3] source intrinsics at the source map's resolution (pixels).
        k_references: [B, N, 3, 3] reference intrinsics at the reference maps' resolution.
        ref_from_source: [B, N, 4, 4] rigid transforms, source camera -> reference camera.
        depths: [B, D, h, w] z-depths per source pixel, or [1, D, 1, 1] hypotheses for all.
        source_size: (h, w) of the source map.
        reference_size: (h', w') of the reference maps.
    Returns:
        grid [B, N, D, h, w, 2] float64 (x, y in [-1, 1] inside, 2 on an axis outside) and
        outside [B, N, D, h, w] bool.
    """
    height, width = source_size
    ref_height, ref_width = reference_size
    k_source = np.asarray(k_source, dtype=np.float64)
    k_references = np.asarray(k_references, dtype=np.float64)
    transform = np.asarray(ref_from_source, dtype=np.float64)
    depths = np.asarray(depths, dtype=np.float64)
    batch, views = k_references.shape[:2]
    grid_y, grid_x = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pixels = np.stack([grid_x.ravel(), grid_y.ravel(), np.ones(height * width)]).astype(np.float64)

    rotation, translation = transform[..., :3, :3], transform[..., :3, 3:4]
    rays = k_references @ rotation @ np.linalg.inv(k_source)[:, None] @ pixels  # [B, N, 3, hw]
    offset = k_references @ translation  # [B, N, 3, 1]
    depth = depths.reshape(depths.shape[0], 1, depths.shape[1], -1)  # [B|1, 1, D, hw|1]
    num_depths = depth.shape[2]

    def coordinate(axis: int) -> np.ndarray:
        """Row ``axis`` of the points K_ref (R K_src^-1 p d + t): [B, N, D, hw] float64."""
        value = rays[:, :, axis, None] * depth
        value += offset[:, :, axis, None]
        return value

    z = coordinate(2)
    outside = z <= 0
    z[np.abs(z) < MIN_ABS_Z] = MIN_ABS_Z
    grid = np.empty((batch, views, num_depths, height * width, 2), dtype=np.float64)
    for axis, size in ((0, ref_width), (1, ref_height)):
        normalised = coordinate(axis)
        normalised /= z
        normalised /= (size - 1) / 2
        normalised -= 1
        off_image = np.abs(normalised) > 1
        normalised[off_image] = 2.0
        outside |= off_image
        grid[..., axis] = normalised
    return (
        grid.reshape(batch, views, num_depths, height, width, 2),
        outside.reshape(batch, views, num_depths, height, width),
    )


def epipolar_sampling(
    intrinsics: np.ndarray,
    ref_from_source: np.ndarray,
    hypotheses: np.ndarray,
    stride: int,
    image_size: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """The grid and outside mask of one attention stage, as the network takes them.

    Args:
        intrinsics: [B, N+1, 3, 3] pixels at ``image_size``, source first.
        ref_from_source: [B, N, 4, 4] in the model's depth unit.
        hypotheses: [D] depths in the model's depth unit, far to near: the model's own values
            (``hypotheses`` in its metadata), not recomputed ones.
        stride: the stage's feature stride (8 for layer2, 16 for layer3, 32 for layer4).
        image_size: (H, W) of the network's input images, multiples of ``stride``.
    Returns:
        grid [B, N, D, H/stride, W/stride, 2] float32 and outside [B, N, D, H/stride, W/stride]
        bool.
    """
    size = (image_size[0] // stride, image_size[1] // stride)
    k = intrinsics_at_stride(intrinsics, stride)
    d = np.asarray(hypotheses, dtype=np.float64).reshape(1, -1, 1, 1)
    grid, outside = project_to_references(k[:, 0], k[:, 1:], ref_from_source, d, size, size)
    return grid.astype(np.float32), outside
