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

A stage may also sample a *band* across the line (``offsets``): each hypothesis' point moved by
c feature cells along the line's normal n, for each c of the stage's offsets (0: the point
itself). n is the unit direction in which the point moves as its depth grows (towards far
depths), turned by +90 degrees in the image (x right, y down); it is the same for every
hypothesis of a source pixel. Where a pixel's line has no direction (no baseline, or the pixel at
the epipole) n is (0, 1). A band sample follows the line's rule on each axis (moved to 2 where
off the image); whether the hypothesis is ``outside`` is decided by its point on the line.
"""

import numpy as np

MIN_ABS_Z = 1e-6
"""|z| below this is replaced by it before dividing (the point is flagged outside anyway)."""
LINE: tuple[float, ...] = (0.0,)
"""The band offsets of a stage that samples the epipolar line alone."""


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
    grid_dtype: type = np.float64,
    offsets: tuple[float, ...] = LINE,
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised sample positions of source pixels, lifted to ``depths``, in every reference view.

    Args:
        k_source: [B, 3, 3] source intrinsics at the source map's resolution (pixels).
        k_references: [B, N, 3, 3] reference intrinsics at the reference maps' resolution.
        ref_from_source: [B, N, 4, 4] rigid transforms, source camera -> reference camera.
        depths: [B, D, h, w] z-depths per source pixel, or [1, D, 1, 1] hypotheses for all.
        source_size: (h, w) of the source map.
        reference_size: (h', w') of the reference maps.
        grid_dtype: the grid's dtype (the maths is float64 either way).
        offsets: the K band offsets, in reference-map pixels along the line's normal (module
            docstring); the default samples the line alone.
    Returns:
        grid [B, N, D*K, h, w, 2] (x, y in [-1, 1] inside, 2 on an axis outside; hypothesis d's
        band sample k at d*K + k) and outside [B, N, D, h, w] bool.
    """
    height, width = source_size
    ref_height, ref_width = reference_size
    k_source = np.asarray(k_source, dtype=np.float64)
    k_references = np.asarray(k_references, dtype=np.float64)
    transform = np.asarray(ref_from_source, dtype=np.float64)
    depths = np.asarray(depths, dtype=np.float64)
    band = np.asarray(offsets, dtype=np.float64)
    batch, views = k_references.shape[:2]
    grid_y, grid_x = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pixels = np.stack([grid_x.ravel(), grid_y.ravel(), np.ones(height * width)]).astype(np.float64)

    rotation, translation = transform[..., :3, :3], transform[..., :3, 3]
    rays = k_references @ rotation @ np.linalg.inv(k_source)[:, None] @ pixels  # [B, N, 3, hw]
    shifts = (k_references @ translation[..., None])[..., 0]  # [B, N, 3]
    depth = depths.reshape(depths.shape[0], depths.shape[1], -1)  # [B|1, D, hw|1]
    num_depths = depth.shape[1]
    grid = np.empty((batch, views, num_depths, len(band), height * width, 2), dtype=grid_dtype)
    outside = np.empty((batch, views, num_depths, height * width), dtype=bool)
    for b in range(batch):  # one reference at a time: its [D, hw] buffers stay in the cache
        for view in range(views):
            _project_view(
                rays[b, view],
                shifts[b, view],
                depth[min(b, depth.shape[0] - 1)],
                band,
                (ref_width, ref_height),
                grid[b, view],
                outside[b, view],
            )
    return (
        grid.reshape(batch, views, num_depths * len(band), height, width, 2),
        outside.reshape(batch, views, num_depths, height, width),
    )


def line_normals(rays: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The unit normal [2, hw] (x, y) of each source pixel's epipolar line in one reference.

    A point's image position is (r_a d + t_a) / (r_z d + t_z) on axis a; its derivative in d is
    (r_a t_z - t_a r_z) / (r_z d + t_z)^2, whose direction does not depend on d. That direction,
    turned by +90 degrees, is the normal; (0, 1) where it vanishes.

    Args:
        rays: [3, hw] K_ref R K_src^-1 p; shift: [3] K_ref t.
    """
    along = rays[:2] * shift[2] - shift[:2, None] * rays[2]  # [2, hw], towards far depths
    length = np.hypot(along[0], along[1])
    normal = np.stack([-along[1], along[0]])
    degenerate = length == 0
    normal[:, ~degenerate] /= length[~degenerate]
    normal[:, degenerate] = [[0.0], [1.0]]
    return normal


def _project_view(
    rays: np.ndarray,
    shift: np.ndarray,
    depth: np.ndarray,
    band: np.ndarray,
    size: tuple[int, int],
    grid: np.ndarray,
    outside: np.ndarray,
) -> None:
    """Fill one reference's ``grid`` [D, K, hw, 2] and ``outside`` [D, hw] from its ``rays``
    [3, hw] (K_ref R K_src^-1 p), ``shift`` [3] (K_ref t), ``depth`` [D, hw|1] and ``band``
    [K] offsets; ``size`` is the reference map's (w', h'). A point's row ``axis`` is
    rays[axis] d + shift[axis]."""
    z = rays[2] * depth
    z += shift[2]
    np.less_equal(z, 0, out=outside)
    magnitude = np.abs(z)
    np.copyto(z, MIN_ABS_Z, where=magnitude < MIN_ABS_Z)
    normal = line_normals(rays, shift) if band.any() else None
    off_image, below = np.empty_like(outside), np.empty_like(outside)
    point, value = np.empty_like(z), np.empty_like(z)
    for axis, extent in enumerate(size):
        np.multiply(rays[axis], depth, out=point)
        point += shift[axis]
        point /= z
        for k, offset in enumerate(band):
            if offset == 0:  # the line itself: adding 0 * normal would change nothing
                np.divide(point, (extent - 1) / 2, out=value)
            else:
                np.add(point, offset * normal[axis], out=value)
                value /= (extent - 1) / 2
            value -= 1
            np.greater(value, 1, out=off_image)  # |value| > 1, without an abs pass
            np.less(value, -1, out=below)
            off_image |= below
            np.copyto(value, 2.0, where=off_image)
            if offset == 0:
                outside |= off_image
            grid[:, k, :, axis] = value


def epipolar_sampling(
    intrinsics: np.ndarray,
    ref_from_source: np.ndarray,
    hypotheses: np.ndarray,
    stride: int,
    image_size: tuple[int, int],
    offsets: tuple[float, ...] = LINE,
) -> tuple[np.ndarray, np.ndarray]:
    """The grid and outside mask of one attention stage, as the network takes them.

    Args:
        intrinsics: [B, N+1, 3, 3] pixels at ``image_size``, source first.
        ref_from_source: [B, N, 4, 4] in the model's depth unit.
        hypotheses: [D] depths in the model's depth unit, far to near: the model's own values
            (``hypotheses`` in its metadata), not recomputed ones.
        stride: the stage's feature stride (8 for layer2, 16 for layer3, 32 for layer4).
        image_size: (H, W) of the network's input images, multiples of ``stride``.
        offsets: the stage's K band offsets in feature cells, 0 among them (``sampling_offsets``
            in the model's metadata); the line alone by default.
    Returns:
        grid [B, N, D*K, H/stride, W/stride, 2] float32 (hypothesis d's band sample k at
        d*K + k) and outside [B, N, D, H/stride, W/stride] bool.
    """
    size = (image_size[0] // stride, image_size[1] // stride)
    k = intrinsics_at_stride(intrinsics, stride)
    d = np.asarray(hypotheses, dtype=np.float64).reshape(1, -1, 1, 1)
    return project_to_references(
        k[:, 0], k[:, 1:], ref_from_source, d, size, size, grid_dtype=np.float32, offsets=offsets
    )
