"""Photometric refinement of a depth map against its neighbour frames (numpy only), before fusion.

The network's depth errors are smooth and shared by neighbouring views of one surface, so a
consistency check can drop them but not mend them. This search mends them where the images can
tell: at half the depth map's size, every pixel's depth is scaled by each of :data:`STEPS`
factors within ``exp(+-SPAN)``; each neighbour's grey image is sampled where the scaled depth
projects; the normalised cross-correlation (NCC) over a :data:`WINDOW`-pixel window scores each
factor, averaged over the :data:`BEST_NEIGHBOURS` best-scoring neighbours (an occluded view
scores low and is left out). A pixel takes the best factor (refined by a parabola through its
two neighbours on the grid) where:

- its window has texture in the frame and in the neighbour (grey variance > :data:`MIN_VARIANCE`),
- the best score is over :data:`MIN_SCORE` and not at either end of the searched span, and
- it is within one step of the median of the factors taken around it (5 x 5), so that lone
  matches in repeated texture do not move single points;

elsewhere the depth stays as it was. The accepted factors are brought back to the depth map's
size (each covers its 2 x 2 block), so the refined map keeps the network's detail and moves it
as a whole. Defaults measured in docs/fusion.md ("Photometric refinement").
"""

from collections.abc import Iterator

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

SPAN = 0.2
"""Log of the largest factor searched: depths from exp(-0.2) = 0.82x to exp(0.2) = 1.22x."""
STEPS = 21
WINDOW = 5
"""NCC window side, in pixels of the half-size search (10 pixels of the depth map)."""
BEST_NEIGHBOURS = 2
MIN_SCORE = 0.3
MIN_VARIANCE = 3e-4
"""Grey variance (grey levels in [0, 1]) a window needs in both images: a standard deviation
of 4.4 levels of 255."""
SCALE = 2
"""The search runs at 1/SCALE of the depth map's size."""
_MEDIAN_SIDE = 5
_FACTORS = np.exp(np.linspace(-SPAN, SPAN, STEPS))
_GREY = np.array([0.299, 0.587, 0.114], np.float32)


def grey_of(colour: np.ndarray) -> np.ndarray:
    """[H, W] float32 grey levels in [0, 1] of an [H, W, 3] uint8 RGB image."""
    return np.asarray(colour, np.float32) @ (_GREY / 255)


def refine_depth(
    depth: np.ndarray,
    grey: np.ndarray,
    intrinsics: np.ndarray,
    world_to_camera: np.ndarray,
    neighbours: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """The refined depth and where it moved; a map with no neighbours, or under
    ``2 * SCALE * WINDOW`` (20) pixels a side, comes back as it is.

    Args:
        depth: [H, W] (pose units; <= 0: none); grey: [H, W] (:func:`grey_of`) of the same frame.
        intrinsics: [3, 3] pixels at H x W (origin at the centre of the top-left pixel).
        world_to_camera: [4, 4] OpenCV axes, pose units.
        neighbours: (grey [h, w], intrinsics [3, 3] at h x w, world_to_camera [4, 4]) per view.
    Returns:
        depth [H, W] float64 (unchanged where not refined) and the refined pixels [H, W] bool.
    """
    depth = np.asarray(depth, np.float64)
    height, width = depth.shape
    if not neighbours or height < 2 * SCALE * WINDOW or width < 2 * SCALE * WINDOW:
        return depth.copy(), np.zeros(depth.shape, bool)
    small_depth = _block_depth(depth)
    source = _Source(small_depth, _block_mean(np.asarray(grey, np.float32)), intrinsics)
    scores = (
        _scores(source, world_to_camera, _block_mean(g), _scaled_intrinsics(k), pose)
        for g, k, pose in neighbours
    )
    score = _mean_of_highest(scores, min(BEST_NEIGHBOURS, len(neighbours)))  # [STEPS, h, w]
    log_factor, accepted = _best_factors(score, small_depth > 0)
    full_log = _to_full(log_factor, (height, width))
    full_accepted = _to_full(accepted, (height, width)) & (depth > 0)
    refined = np.where(full_accepted, depth * np.exp(full_log), depth)
    return refined, full_accepted


def _mean_of_highest(scores: Iterator[np.ndarray], count: int) -> np.ndarray:
    """Element by element, the mean of the ``count`` highest of the neighbours' [STEPS, h, w]
    ``scores`` (each inserted into a sorted list of ``count`` arrays: no stack of them all)."""
    highest: list[np.ndarray] = []  # highest first, element by element
    for score in scores:
        for index, kept in enumerate(highest):
            highest[index], score = np.maximum(kept, score), np.minimum(kept, score)
        if len(highest) < count:
            highest.append(score)
    return sum(highest[1:], highest[0]) / len(highest)


class _Source:
    """What every neighbour's scores need of the frame, at the search's size: its pixels lifted
    by the depth ``points`` [3, P] (its camera's frame), its grey window means and variances, and
    where a window has texture and depth."""

    def __init__(self, depth: np.ndarray, grey: np.ndarray, intrinsics: np.ndarray) -> None:
        """``depth``, ``grey`` [h, w] at the search's size; ``intrinsics`` at the map's size."""
        self.shape = depth.shape
        v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
        rays = np.linalg.inv(_scaled_intrinsics(intrinsics)) @ np.stack(
            [u.ravel(), v.ravel(), np.ones(u.size)]
        )
        self.points = rays * depth.ravel()
        self.grey = grey
        self.mean = _box(grey)
        self.variance = _box(grey * grey) - self.mean**2
        self.textured = (self.variance > MIN_VARIANCE) & (depth > 0)


def _scores(
    source: _Source,
    source_pose: np.ndarray,
    grey: np.ndarray,
    k_other: np.ndarray,
    other_pose: np.ndarray,
) -> np.ndarray:
    """[STEPS, h, w] float32 NCC of each factor with one neighbour (``grey`` and ``k_other`` at
    the search's size); -1 where it cannot tell (outside the neighbour, no depth, no texture)."""
    height, width = source.shape
    relative = other_pose @ np.linalg.inv(source_pose)
    direction = (k_other @ relative[:3, :3] @ source.points).astype(np.float32)  # [3, P]
    shift = (k_other @ relative[:3, 3]).astype(np.float32)  # pixels to 1e-5 in float32
    out = np.full((STEPS, height, width), -1.0, np.float32)
    for step, factor in enumerate(_FACTORS):
        image = direction * factor + shift[:, None]
        z = image[2]
        ahead = z > 1e-9
        z = np.where(ahead, z, 1.0)
        x = (image[0] / z).reshape(height, width)
        y = (image[1] / z).reshape(height, width)
        sampled, inside = _bilinear(grey, x, y)
        inside &= ahead.reshape(height, width)
        sampled = np.where(inside, sampled, 0.0).astype(np.float32)
        whole = _box(inside.astype(np.float32)) > 0.999
        mean = _box(sampled)
        var = _box(sampled * sampled) - mean**2
        covariance = _box(source.grey * sampled) - source.mean * mean
        ncc = covariance / np.sqrt(np.maximum(source.variance * var, 1e-12))
        usable = whole & source.textured & (var > MIN_VARIANCE)
        out[step] = np.where(usable, ncc, -1.0)
    return out


def _best_factors(score: np.ndarray, has_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of [STEPS, h, w] scores: the log factor (float32, parabola-refined) and whether
    it is taken (see the module docstring)."""
    best = score.argmax(axis=0)
    best_score = np.take_along_axis(score, best[None], 0)[0]
    inner = np.clip(best, 1, STEPS - 2)
    before, at, after = (np.take_along_axis(score, (inner + d)[None], 0)[0] for d in (-1, 0, 1))
    curvature = before - 2 * at + after
    peaked = curvature < -1e-6
    offset = np.where(peaked, 0.5 * (before - after) / np.where(peaked, curvature, -1.0), 0.0)
    step = 2 * SPAN / (STEPS - 1)
    log_factor = (np.log(_FACTORS)[inner] + np.clip(offset, -0.5, 0.5) * step).astype(np.float32)
    accepted = (best_score > MIN_SCORE) & (best > 0) & (best < STEPS - 1) & has_depth
    taken = np.where(accepted, log_factor, 0.0).astype(np.float32)
    accepted &= np.abs(log_factor - _median(taken)) < step
    return np.where(accepted, log_factor, 0.0).astype(np.float32), accepted


def _box(image: np.ndarray) -> np.ndarray:
    """The mean over a :data:`WINDOW` x :data:`WINDOW` window (edges replicated), [h, w] float32:
    the sum of shifted rows, then of shifted columns (25 terms in [0, 1]: float32 holds them to
    1e-7, far under :data:`MIN_VARIANCE`)."""
    height, width = image.shape
    padded = np.pad(np.asarray(image, np.float32), WINDOW // 2, mode="edge")
    rows = padded[:, :width].copy()
    for offset in range(1, WINDOW):
        rows += padded[:, offset : offset + width]
    total = rows[:height].copy()
    for offset in range(1, WINDOW):
        total += rows[offset : offset + height]
    return total / WINDOW**2


def _median(image: np.ndarray) -> np.ndarray:
    """The median over a 5 x 5 window (edges replicated), [h, w]."""
    radius = _MEDIAN_SIDE // 2
    windows = sliding_window_view(np.pad(image, radius, mode="edge"), (_MEDIAN_SIDE,) * 2)
    return np.median(windows.reshape(*image.shape, -1), axis=-1)


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``image`` [h, w] at float pixel positions ``x``, ``y`` [H, W], and where they lie inside."""
    height, width = image.shape
    inside = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    x, y = np.where(inside, x, 0), np.where(inside, y, 0)
    x0 = np.minimum(x.astype(np.intp), width - 2)  # x0 + 1 stays inside; fx reaches 1 there
    y0 = np.minimum(y.astype(np.intp), height - 2)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    flat = image.ravel()
    index = y0 * width + x0
    top = flat[index] * (1 - fx) + flat[index + 1] * fx
    bottom = flat[index + width] * (1 - fx) + flat[index + width + 1] * fx
    return top * (1 - fy) + bottom * fy, inside


def _block_mean(image: np.ndarray) -> np.ndarray:
    """[H // SCALE, W // SCALE] means of SCALE x SCALE blocks (the last odd row/column dropped)."""
    h, w = image.shape[0] // SCALE, image.shape[1] // SCALE
    blocks = np.asarray(image[: h * SCALE, : w * SCALE], np.float32)
    return blocks.reshape(h, SCALE, w, SCALE).mean(axis=(1, 3))


def _block_depth(depth: np.ndarray) -> np.ndarray:
    """Each block's mean of the depths it has (0 where it has none)."""
    h, w = depth.shape[0] // SCALE, depth.shape[1] // SCALE
    blocks = depth[: h * SCALE, : w * SCALE].reshape(h, SCALE, w, SCALE)
    has = blocks > 0
    count = has.sum(axis=(1, 3))
    total = np.where(has, blocks, 0).sum(axis=(1, 3))
    return np.divide(total, count, out=np.zeros((h, w)), where=count > 0)


def _scaled_intrinsics(k: np.ndarray) -> np.ndarray:
    """[3, 3] for the blocks' grid: a block's centre is pixel SCALE * i + (SCALE - 1) / 2."""
    small = np.array(k, np.float64)
    small[:2, :2] /= SCALE
    small[:2, 2] = (small[:2, 2] - (SCALE - 1) / 2) / SCALE
    return small


def _to_full(small: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The blocks' values on the depth map's [H, W] grid (the dropped edge takes its neighbour's)."""
    grown = np.repeat(np.repeat(small, SCALE, axis=0), SCALE, axis=1)
    pad = ((0, shape[0] - grown.shape[0]), (0, shape[1] - grown.shape[1]))
    return np.pad(grown, pad, mode="edge")
