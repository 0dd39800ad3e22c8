"""Each reference's rotation refined by dense photometric alignment through the network's depth.

A rotation error of a degree moves a reference's epipolar lines by about a feature cell at
288x384 (more at finer working resolutions), and no tolerance in the matching removes the bias
it leaves in the triangulated depth. Given the depth of a first pass, the rotation of each
reference about its own camera centre is searched for the one under which the reference,
warped into the source through that depth, looks most like the source (the mean absolute
difference of grey levels, unblurred, over the pixels that land inside it, every second one in
each direction); the network then runs again with those rotations. The translations are kept as
given.

A correction that lowers its reference's cost by less than :data:`MIN_COST_DROP` is not made:
with right poses the first pass's own depth errors still pull the search a few tenths of a
degree away, and such a turn costs more depth accuracy than it mends. A correction under
:data:`SMALL_TURN_DEG` must remove :data:`SMALL_TURN_MIN_DROP` of the cost: that is where those
turns lie. Where no reference is turned, the second pass is not needed.

The search is a pattern search: steps of :data:`STEPS_DEG` along each axis of a rotation vector,
within :data:`MAX_CORRECTION_DEG` of the given rotation.

A working resolution far above the model's default has its first pass and its search made at
the default's pixel count instead (:func:`first_pass_resolution`), and the pass at the working
resolution follows with the refined rotations, turned or not: a degree moves the epipolar lines
by more feature cells the finer the resolution, and the coarser first depth is less bent by it.

Where a reference was turned, the depth of the pass through the refined poses is multiplied by
the factor under which it best explains the images (:func:`refined_depth_scale`): the references'
rotations are searched again through the depth times each factor of :data:`DEPTH_SCALES`, and
the factor whose lowest costs sum least is taken. A degree of rotation error, and the 2 cm of
centre error that goes with it in the noise the refinement was made for, leave the network's
depth too near or too far as a whole, more than the rotations' search takes away; the factor
takes part of that. It is not tried where no reference turned: with poses that need no turn, it
costs more accuracy than it brings.
"""

from collections.abc import Callable

import cv2
import numpy as np

from mvs2d_contract.onnx_io import default_working_resolution

STEPS_DEG = (0.5, 0.25, 0.125, 0.0625)
MAX_CORRECTION_DEG = 2.0
MIN_INSIDE_SHARE = 0.1
"""A rotation under which less of the source than this lands inside the reference is refused."""
MIN_COST_DROP = 0.04
"""The least share of its cost a reference's correction must remove to be made. First chosen on
48 validation scenes at 288x384 and 480x640 with blurred greys (2%, 3%, 5% and 10% tried; 3%): a
search from poses off by 1 degree / 2 cm removed a median 13-15% of a reference's cost (a tenth
of them under 3.3%), one from right poses a median 0.3-0.6% (a tenth over 3.1-4.9%). With the
greys unblurred, 4% against 3% on 8 validation sets (two of 24 scenes at each working
resolution): refined AbsRel with poses off better or equal on 7 (0.0018 worse on one at
192x256), with right poses better or equal on all 8; 2% and 5%, on four of the sets, worse
than 4% on some (by up to 0.0019 and 0.0085)."""
SMALL_TURN_DEG = 0.5
"""Corrections smaller than this (degrees) must remove :data:`SMALL_TURN_MIN_DROP` of their
reference's cost, not :data:`MIN_COST_DROP`. On 8 validation sets (24 scenes of 2 references
each, two sets at each working resolution from 192x256 to 480x640, the bundled v2.1), of the 384
searches from right poses 36 found a turn under 0.5 degree that removed 4% or more, 27 of them
under 10%; of the 384 from poses off by 1 degree / 2 cm, 3 did, each removing over 10%. On the
real ScanNet frames the turns from ScanNet's own poses are 0.13-0.52 degree removing 1.8-5.0%;
from perturbed poses one reference of the two turns 0.45-1.15 degree, removing 19-22%."""
SMALL_TURN_MIN_DROP = 0.10
"""The least share of its cost a correction under :data:`SMALL_TURN_DEG` must remove. Against
the 4% rule alone, on those 8 validation sets: refined AbsRel from poses off the same on every
set, from right poses better or equal on every set (by up to 0.0019); the real frame at
480x640 with its own poses 0.1158 instead of 0.1255 (no turn; at 288x384 0.0829 instead of
0.0822), with perturbed poses the same at every working resolution. (Validation on OpenVINO
fp32, the real frame on cpu/fp32.)"""
PIXEL_STRIDE = 2
"""The cost is taken over every second source pixel in each direction: 4x fewer points and a
3.5-4.0x faster search from 288x384 up, and on validation scenes the refined depth within 0.001
AbsRel of the cost over every pixel (48 scenes at 288x384 to 480x640 and 24 at 192x256 with the
greys blurred as they were then; 24 at 288x384 and 384x512 unblurred)."""
FIRST_PASS_MIN_SCALE = 2.0
"""How many times the pixels of the model's default working resolution a working resolution must
hold for its first pass and search to run at the default's pixel count
(:func:`first_pass_resolution`). Chosen for the bundled v2.2 (default 288x384) on 32 validation
scenes per working resolution (seeds ``VALIDATION_SEED_BASE + 5000`` on, 17 rooms and 15 clutter,
openvino/fp32): at 480x640 (2.8x the pixels) the refined AbsRel with poses off by 1 degree / 2 cm
went from 0.1729 to 0.1659 (rooms 0.1734 -> 0.1673, clutter 0.1722 -> 0.1643), with right poses
0.1029 -> 0.1026; at 384x512 (1.8x) 0.1656 -> 0.1646, the rooms better (0.1664 -> 0.1608) and the
clutter worse (0.1647 -> 0.1688). (A first pass at 192x256, under the default, had gained more on
validation and lost on the test split.)"""
DEPTH_SCALE_STEP = 1.5**0.1
"""The ratio of neighbouring factors of :data:`DEPTH_SCALES` (4.1%)."""
DEPTH_SCALES = DEPTH_SCALE_STEP ** np.arange(-3, 4)
"""The factors (0.89 to 1.13) :func:`refined_depth_scale` tries on the depth of a pass whose
references were turned. Chosen on five validation sets of 32 scenes (seeds
``VALIDATION_SEED_BASE + 5000`` on at 192x256, 288x384, 384x512 and 480x640, ``+ 6000`` on at
384x512; the bundled v2.2 on openvino/fp32): the factors within 1.15, 1.25 or 1.5 of 1 (7, 11 or
21 of these steps) gave refined AbsRel summed over the five sets, poses off by 1 degree / 2 cm
and right, of 1.330, 1.338 and 1.336 (1.403 without a factor); the narrowest is also the
cheapest. Tried on every pass instead, not only where a reference turned: worse with right
poses on every set (by 0.001-0.007)."""
GREY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def first_pass_resolution(size: tuple[int, int], default_pixels: int) -> tuple[int, int]:
    """(H, W) the first pass and the search run at, for refined rotations at working ``size``
    (H, W) with a model whose default working resolution has ``default_pixels``: ``size``
    itself, or where it holds at least :data:`FIRST_PASS_MIN_SCALE` times as many, about
    ``default_pixels`` at its aspect.

    >>> first_pass_resolution((480, 640), 288 * 384), first_pass_resolution((384, 512), 288 * 384)
    ((288, 384), (384, 512))
    """
    if size[0] * size[1] < FIRST_PASS_MIN_SCALE * default_pixels:
        return size
    return default_working_resolution(size, default_pixels)


def grey_view(view: np.ndarray) -> np.ndarray:
    """[H, W] float32 grey levels of a network view [3, H, W] in [0, 1]. Not blurred: against the
    Gaussian blur of sigma 1 px used until 2026-12-21, the refined depth is 0.0013-0.0090 AbsRel
    better with poses off on each of 8 validation sets (two of 24 scenes at each working
    resolution; sigma 0.5 and 0.35 lay between), and from 0.0053 better to 0.0009 worse with
    right poses."""
    return np.tensordot(GREY_WEIGHTS, view, axes=1).astype(np.float32)


def rotation_matrix(vector: np.ndarray) -> np.ndarray:
    """The 3x3 rotation of a rotation vector (axis times angle in radians; Rodrigues)."""
    return cv2.Rodrigues(np.asarray(vector, dtype=np.float64))[0]


def turned(ref_from_source: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """``ref_from_source`` [4, 4] turned by ``vector`` about the reference camera's centre: R' =
    dR R and t' = dR t, which keeps the centre -R^T t."""
    correction = rotation_matrix(vector)
    out = ref_from_source.copy()
    out[:3, :3] = correction @ ref_from_source[:3, :3]
    out[:3, 3] = correction @ ref_from_source[:3, 3]
    return out


class PhotometricCost:
    """The mean absolute grey-level difference between the source and one reference warped into
    it through the source's depth, as a function of the reference's pose (over every
    :data:`PIXEL_STRIDE`-th source pixel in each direction)."""

    def __init__(
        self,
        source_grey: np.ndarray,
        reference_grey: np.ndarray,
        k_source: np.ndarray,
        k_reference: np.ndarray,
        depth: np.ndarray,
    ) -> None:
        """Greys [H, W] (:func:`grey_view`), intrinsics [3, 3] at H x W, depth [H, W] in the
        poses' unit (the first pass's, at the working resolution)."""
        height, width = depth.shape
        ys, xs = np.mgrid[0:height:PIXEL_STRIDE, 0:width:PIXEL_STRIDE]
        self.grid = ys.shape
        """The shape of the source pixels the cost is taken over."""
        pixels = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        lifted = np.linalg.inv(k_source) @ pixels * depth[ys, xs].ravel()
        self.points = lifted.astype(np.float32)
        """[3, P] those pixels lifted by the depth, in the source camera's frame."""
        self.source = np.asarray(source_grey, dtype=np.float32)[ys, xs]
        self.reference = np.asarray(reference_grey, dtype=np.float32)
        self.k = np.asarray(k_reference, dtype=np.float64)
        self.size = (height, width)

    def __call__(self, ref_from_source: np.ndarray) -> float:
        """The cost of ``ref_from_source`` [4, 4]; inf where under :data:`MIN_INSIDE_SHARE` of
        the source lands inside the reference. One [3, 4] projection K [R | t] per call, in
        float32 (under a thousandth of a pixel of error at 2048 pixels)."""
        height, width = self.size
        projection = self.k @ ref_from_source[:3, :4]
        image = projection[:, :3].astype(np.float32) @ self.points
        image += projection[:, 3:].astype(np.float32)
        z = image[2]  # K's last row is (0, 0, 1): the depth in the reference
        ahead = z > 0
        np.maximum(z, 1e-6, out=z)
        x, y = image[0] / z, image[1] / z
        inside = ahead & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
        if np.count_nonzero(inside) < MIN_INSIDE_SHARE * inside.size:
            return np.inf
        sampled = cv2.remap(
            self.reference, x.reshape(self.grid), y.reshape(self.grid), cv2.INTER_LINEAR
        )
        difference = cv2.absdiff(sampled, self.source)
        return float(cv2.mean(difference, mask=inside.reshape(self.grid).view(np.uint8))[0])


def _pattern_search(
    cost: Callable[[np.ndarray], float], ref_from_source: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """The rotation vector (radians) that :func:`turned` applies to ``ref_from_source`` [4, 4]
    for the lowest ``cost`` of a pose the pattern search finds, that cost, and the given pose's.

    Every step is a whole number of the finest one, so a candidate is a point of that lattice
    and each is costed once (a search comes back to the point it left at every move)."""
    finest = min(STEPS_DEG)
    unit = np.radians(finest)
    limit = MAX_CORRECTION_DEG / finest  # in lattice units
    origin = (0, 0, 0)
    costs = {origin: cost(ref_from_source)}

    def cost_at(point: tuple[int, ...]) -> float:
        if point not in costs:
            costs[point] = cost(turned(ref_from_source, np.array(point) * unit))
        return costs[point]

    point = origin
    for step in (round(s / finest) for s in STEPS_DEG):
        improved = True
        while improved:
            improved = False
            for axis in range(3):
                for sign in (1, -1):
                    moved = list(point)
                    moved[axis] += sign * step
                    candidate = tuple(moved)
                    if np.linalg.norm(candidate) > limit:
                        continue
                    if cost_at(candidate) < costs[point]:
                        point, improved = candidate, True
    return np.array(point) * unit, costs[point], costs[origin]


def refine_rotation(cost: Callable[[np.ndarray], float], ref_from_source: np.ndarray) -> np.ndarray:
    """The rotation vector (radians) that :func:`turned` applies to ``ref_from_source`` [4, 4] for
    the lowest ``cost`` of a pose (a :class:`PhotometricCost`) the pattern search finds; zero
    where that is not at least :data:`MIN_COST_DROP` of the given pose's cost lower
    (:data:`SMALL_TURN_MIN_DROP` for a turn under :data:`SMALL_TURN_DEG`)."""
    vector, lowest, given = _pattern_search(cost, ref_from_source)
    small = np.degrees(np.linalg.norm(vector)) < SMALL_TURN_DEG
    least_drop = SMALL_TURN_MIN_DROP if small else MIN_COST_DROP
    return vector if lowest <= (1 - least_drop) * given else np.zeros(3)


def refined_poses(
    source_view: np.ndarray,
    reference_views: list[np.ndarray],
    intrinsics: np.ndarray,
    ref_from_source: np.ndarray,
    depth: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Every reference's pose with its rotation refined, and each correction's angle.

    Args:
        source_view: [3, H, W] in [0, 1]; reference_views: N of the same, at the same size.
        intrinsics: [N+1, 3, 3] pixels at H x W, source first.
        ref_from_source: [N, 4, 4] rigid, in the depth's unit.
        depth: [H, W] the first pass's depth of the source.
    Returns:
        ref_from_source [N, 4, 4] refined, and the corrections [N] in degrees.
    """
    source = grey_view(source_view)
    poses, angles = [], []
    for index, view in enumerate(reference_views):
        cost = PhotometricCost(source, grey_view(view), intrinsics[0], intrinsics[index + 1], depth)
        vector = refine_rotation(cost, ref_from_source[index])
        poses.append(turned(ref_from_source[index], vector))
        angles.append(float(np.degrees(np.linalg.norm(vector))))
    return np.stack(poses), np.array(angles)


def refined_depth_scale(
    source_view: np.ndarray,
    reference_views: list[np.ndarray],
    intrinsics: np.ndarray,
    ref_from_source: np.ndarray,
    depth: np.ndarray,
) -> float:
    """The factor of :data:`DEPTH_SCALES` (refined between its neighbours) under which ``depth``
    lets the references, each with its rotation searched again from ``ref_from_source``, look
    most like the source: the sum over references of each one's lowest :class:`PhotometricCost`
    through ``depth`` times the factor. A minimum inside the range is refined by the parabola
    through it and its neighbours (in log scale); one at an end is that end.

    Args:
        source_view: [3, H, W] in [0, 1]; reference_views: N of the same, at the same size.
        intrinsics: [N+1, 3, 3] pixels at H x W, source first.
        ref_from_source: [N, 4, 4] rigid, in the depth's unit (the refined poses).
        depth: [H, W] the depth of the pass through those poses.
    """
    source = grey_view(source_view)
    greys = [grey_view(view) for view in reference_views]
    totals = np.zeros(len(DEPTH_SCALES))
    for index, scale in enumerate(DEPTH_SCALES):
        for view, grey in enumerate(greys):
            cost = PhotometricCost(source, grey, intrinsics[0], intrinsics[view + 1], depth * scale)
            totals[index] += _pattern_search(cost, ref_from_source[view])[1]
    best = int(np.argmin(totals))
    if best in (0, len(totals) - 1):
        return float(DEPTH_SCALES[best])
    before, at, after = totals[best - 1 : best + 2]
    curvature = before - 2 * at + after
    offset = 0.5 * (before - after) / curvature if curvature > 0 else 0.0
    return float(DEPTH_SCALES[best] * DEPTH_SCALE_STEP**offset)
