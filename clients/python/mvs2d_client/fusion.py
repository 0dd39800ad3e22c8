"""Consistency fusion of depth maps into one point cloud (numpy only), streamed frame by frame.

With ``refine`` (the default), each frame's depth is first refined photometrically against the
same neighbours (:mod:`mvs2d_client.photometric`; it needs each frame's colour). Then, for each
frame, every pixel's depth is back-projected, projected into the frame's neighbours (the
scan's reference rule, :func:`mvs2d_client.scene.choose_references`), and the neighbour's own
depth there is back-projected and projected back. A neighbour *agrees* where that round trip
lands within ``max_pixel_error`` pixels and ``max_relative_depth`` of the frame's depth. A pixel
is kept where at least ``min_agreeing`` neighbours agree and its confidence passes
``min_confidence``; its point is the mean of its own and the agreeing neighbours' points, with
their mean colour and the normal of the frame's depth surface.

Everything is in the world frame of the given poses and in their unit. Memory: one frame's maps
and a bounded window of neighbours' (``window``); points go to disk as they are made.
"""

import contextlib
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mvs2d_client.camera import back_project, to_world
from mvs2d_client.photometric import grey_of, refine_depth
from mvs2d_client.ply import GREY, PlyWriter
from mvs2d_client.scene import choose_references


@dataclass(frozen=True)
class FusionSettings:
    """The thresholds (defaults measured in docs/fusion.md)."""

    neighbours: int = 4
    """Views checked per frame, chosen as the scan chooses references."""
    min_agreeing: int = 1
    """Neighbours that must agree for a pixel to be kept (0: every pixel is kept, averaged with
    the neighbours that agree: the refinement and the averaging without the filter)."""
    max_relative_depth: float = 0.10
    """|reprojected depth - depth| / depth for agreement."""
    max_pixel_error: float = 4.0
    """Distance (pixels) between a pixel and its round trip through a neighbour."""
    min_confidence: float = 0.0
    """Pixels whose confidence is below are dropped."""
    window: int = 8
    """Frames' maps kept in memory at once (the others are read again when needed)."""
    refine: bool = True
    """Refine each frame's depth photometrically against its neighbours first
    (:mod:`mvs2d_client.photometric`); needs each frame's colour."""

    def __post_init__(self) -> None:
        if self.neighbours < 1 or not 0 <= self.min_agreeing <= self.neighbours:
            raise ValueError(
                f"fusion: need 0 <= min_agreeing ({self.min_agreeing}) <= neighbours "
                f"({self.neighbours})"
            )
        if not (self.max_relative_depth > 0 and self.max_pixel_error > 0):
            raise ValueError("fusion: the depth and pixel thresholds must be > 0")
        if not 0 <= self.min_confidence <= 1:
            raise ValueError(f"fusion: min_confidence must be in [0, 1], got {self.min_confidence}")
        if self.window < self.neighbours + 1:
            raise ValueError(f"fusion: window ({self.window}) must hold a frame and its neighbours")


@dataclass
class FrameMaps:
    """What fusion reads of one frame: [H, W] ``depth`` (pose units; <= 0 or NaN: none),
    [H, W] ``confidence`` in [0, 1], [H, W, 3] uint8 ``colour`` (None: grey)."""

    depth: np.ndarray
    confidence: np.ndarray
    colour: np.ndarray | None


@dataclass
class FusionFrame:
    """One frame's geometry and how to read its maps: ``intrinsics`` [3, 3] (pixels, at the
    depth map's size), ``world_to_camera`` [4, 4] (OpenCV axes, pose units)."""

    name: str
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    read: Callable[[], FrameMaps]


@dataclass
class FilteredFrame:
    """A frame's fused points (world frame, pose units): ``points`` and ``normals`` [M, 3]
    float64, ``colours`` [M, 3] uint8; its ``depth`` [H, W] where kept (0 elsewhere) and its
    ``colour`` image, for a TSDF."""

    frame: FusionFrame
    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    depth: np.ndarray
    colour: np.ndarray | None


@dataclass
class FusionReport:
    """``points`` written, and ``kept`` points per frame name."""

    points: int
    kept: dict[str, int]


class _MapCache:
    """The maps of at most ``size`` frames, least recently used out first; each frame's depth
    is read as float64 with NaN as 0 (no depth), once per load. With ``refine_with`` (each
    frame's neighbour indices) and a ``folder``, a frame's depth is refined photometrically
    against those neighbours the first time it is loaded and kept in ``folder`` for later loads."""

    def __init__(
        self,
        frames: list[FusionFrame],
        size: int,
        refine_with: list[list[int]] | None = None,
        folder: Path | None = None,
    ) -> None:
        self.frames, self.size = frames, size
        self.refine_with, self.folder = refine_with, folder
        self.maps: OrderedDict[int, FrameMaps] = OrderedDict()
        self.greys: OrderedDict[int, np.ndarray] = OrderedDict()

    def __getitem__(self, index: int) -> FrameMaps:
        if index in self.maps:
            self.maps.move_to_end(index)
        else:
            maps = self.frames[index].read()
            maps.depth = np.nan_to_num(np.asarray(maps.depth, np.float64), nan=0.0)
            _check_sizes(self.frames[index].name, maps)
            if self.refine_with is not None:
                maps.depth = self._refined(index, maps)
            self.maps[index] = maps
            if len(self.maps) > self.size:
                self.maps.popitem(last=False)
        return self.maps[index]

    def _refined(self, index: int, maps: FrameMaps) -> np.ndarray:
        path = self.folder / f"{index}.npy"  # float32: half the disk, 1e-7 relative
        if path.is_file():
            return np.load(path).astype(np.float64)
        frame, own = self.frames[index], self._grey(index, maps)
        neighbours = [
            (self._grey(j), self.frames[j].intrinsics, self.frames[j].world_to_camera)
            for j in self.refine_with[index]
        ]
        depth, _ = refine_depth(
            maps.depth, own, frame.intrinsics, frame.world_to_camera, neighbours
        )
        stored = depth.astype(np.float32)
        np.save(path, stored)
        return stored.astype(np.float64)  # as a later load of it reads

    def _grey(self, index: int, maps: FrameMaps | None = None) -> np.ndarray:
        """Frame ``index``'s grey image (its maps read where not given), the last ``size`` kept."""
        if index not in self.greys:
            colour = (maps or self.frames[index].read()).colour
            if colour is None:
                raise ValueError(
                    f"{self.frames[index].name}: photometric refinement needs the frame's "
                    "colour image (refine=False fuses without it)"
                )
            self.greys[index] = grey_of(colour)
            if len(self.greys) > self.size:
                self.greys.popitem(last=False)
        self.greys.move_to_end(index)
        return self.greys[index]


def _check_sizes(name: str, maps: FrameMaps) -> None:
    """A ValueError naming the frame where its confidence or colour is not the depth's size."""
    height, width = maps.depth.shape
    others = {"confidence": maps.confidence, "colour": maps.colour}
    for what, image in others.items():
        if image is not None and np.shape(image)[:2] != (height, width):
            shape = np.shape(image)
            raise ValueError(
                f"{name}: {what} {shape[1]}x{shape[0]} and depth {width}x{height} differ"
            )


def fuse(
    frames: list[FusionFrame],
    path: str | Path,
    settings: FusionSettings = FusionSettings(),
    consumer: Callable[[FilteredFrame], None] | None = None,
) -> FusionReport:
    """Writes the fused cloud of ``frames`` to the PLY ``path`` (xyz, normals, colour), frame by
    frame; ``consumer`` (e.g. a TSDF) sees each filtered frame too."""
    kept = {}
    with PlyWriter(path, normals=True) as ply:
        for filtered in filter_frames(frames, settings):
            ply.add(filtered.points, filtered.colours, filtered.normals)
            kept[filtered.frame.name] = len(filtered.points)
            if consumer is not None:
                consumer(filtered)
    return FusionReport(sum(kept.values()), kept)


def filter_frames(
    frames: list[FusionFrame], settings: FusionSettings = FusionSettings()
) -> Iterator[FilteredFrame]:
    """Each frame's consistent points, in frame order (see the module docstring)."""
    with _frame_maps(frames, settings) as (neighbours, cache):
        for index, frame in enumerate(frames):
            own = cache[index]
            others = [(frames[j], cache[j]) for j in neighbours[index]]
            yield _filter_one(frame, own, others, settings)


def refined_depths(
    frames: list[FusionFrame], settings: FusionSettings = FusionSettings()
) -> Iterator[np.ndarray]:
    """Each frame's depth [H, W] float64 (0: none) refined photometrically as fusion refines it
    before its check (against the same neighbours), in frame order."""
    with _frame_maps(frames, replace(settings, refine=True)) as (_, cache):
        for index in range(len(frames)):
            yield cache[index].depth


@contextlib.contextmanager
def _frame_maps(
    frames: list[FusionFrame], settings: FusionSettings
) -> Iterator[tuple[list[list[int]], _MapCache]]:
    """Each frame's neighbour indices and the frames' map cache (refining where ``settings``
    say so, its refined maps in a temporary folder while this lasts)."""
    poses = np.stack([frame.world_to_camera for frame in frames])
    neighbours = [
        choose_references(poses, index, "world_to_camera", settings.neighbours)
        for index in range(len(frames))
    ]
    refined_maps = (
        tempfile.TemporaryDirectory(prefix="mvs2d-fusion-")
        if settings.refine
        else contextlib.nullcontext()
    )
    with refined_maps as folder:
        refine_with = neighbours if settings.refine else None
        yield neighbours, _MapCache(frames, settings.window, refine_with, folder and Path(folder))


def _filter_one(
    frame: FusionFrame,
    own: FrameMaps,
    neighbours: list[tuple[FusionFrame, FrameMaps]],
    settings: FusionSettings,
) -> FilteredFrame:
    """The round trips run in this frame's camera: one 3x3 map and a shift per direction and
    neighbour (each frame's K and the relative pose composed), on [3, M] columns of pixels."""
    depth = own.depth  # float64, NaN cleaned (see _MapCache)
    height, width = depth.shape
    valid = (depth > 0) & (np.asarray(own.confidence) >= settings.min_confidence)
    v, u = np.nonzero(valid)
    d = depth[v, u]
    pixels = _homogeneous(u, v)
    camera = np.linalg.inv(frame.intrinsics) @ pixels * d  # [3, M], this camera
    max_squared_error = settings.max_pixel_error**2
    point_sum = camera.copy()
    colour_sum = _colours(own.colour, v * width + u).astype(np.int32)
    agreeing = np.zeros(len(d), np.int64)
    for other, maps in neighbours:
        to_other = other.world_to_camera @ _rigid_inverse(frame.world_to_camera)
        there = _transform(
            other.intrinsics @ to_other[:3, :3], other.intrinsics @ to_other[:3, 3], camera
        )
        ui, vi, z = _pixels(there)
        other_depth = maps.depth
        oh, ow = other_depth.shape
        inside = (z > 0) & (ui >= 0) & (ui < ow) & (vi >= 0) & (vi < oh)
        flat = np.where(inside, vi * ow + ui, 0)
        seen = np.where(inside, np.take(other_depth, flat), 0.0)
        back_pose = _rigid_inverse(to_other)
        back = _transform(  # the neighbour's point at (ui, vi), in this camera
            back_pose[:3, :3] @ np.linalg.inv(other.intrinsics),
            back_pose[:3, 3],
            _homogeneous(ui, vi) * seen,
        )
        bx, by, bz = _pixels(frame.intrinsics @ back, rounded=False)
        agrees = (
            inside
            & (seen > 0)
            & (bz > 0)
            & ((bx - pixels[0]) ** 2 + (by - pixels[1]) ** 2 <= max_squared_error)
            & (np.abs(bz - d) <= settings.max_relative_depth * d)
        )
        agreeing += agrees
        np.add(point_sum, back, out=point_sum, where=agrees)
        colours = _colours(maps.colour, flat) * agrees[:, None]  # uint8
        colour_sum += colours
    keep = agreeing >= settings.min_agreeing
    count = agreeing[keep] + 1
    normals = _normals(frame, depth)[v[keep], u[keep]]
    kept_depth = np.zeros((height, width))
    kept_depth[v[keep], u[keep]] = d[keep]
    return FilteredFrame(
        frame,
        to_world(frame.world_to_camera, (point_sum[:, keep] / count).T),
        normals,
        np.round(colour_sum[keep] / count[:, None]).astype(np.uint8),
        kept_depth,
        own.colour,
    )


def _homogeneous(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[3, M] float64 columns (u, v, 1) of pixels [M]."""
    columns = np.ones((3, len(u)))
    columns[0], columns[1] = u, v
    return columns


def _rigid_inverse(pose: np.ndarray) -> np.ndarray:
    """The inverse of a rigid [4, 4] transform (the exact inverse of its rotation)."""
    inverse = np.eye(4)
    inverse[:3, :3] = np.linalg.inv(pose[:3, :3])
    inverse[:3, 3] = -inverse[:3, :3] @ pose[:3, 3]
    return inverse


def _transform(matrix: np.ndarray, shift: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """``matrix`` [3, 3] @ ``columns`` [3, M] + ``shift`` [3]."""
    out = matrix @ columns
    out += shift[:, None]
    return out


def _pixels(image: np.ndarray, rounded: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel x, y [M] (rounded to integers, or not) and z [M] of [3, M] image-plane columns
    K p (K's last row is 0 0 1, so z is the camera depth); meaningless where z <= 0."""
    z = image[2]
    scale = 1.0 / np.where(z > 0, z, 1.0)
    x, y = image[0] * scale, image[1] * scale
    if rounded:
        x, y = np.rint(x).astype(np.intp), np.rint(y).astype(np.intp)
    return x, y, z


def _colours(colour: np.ndarray | None, flat: np.ndarray) -> np.ndarray:
    """[M, 3] uint8 colours at the pixels of flat indices ``flat`` (grey without an image)."""
    if colour is None:
        return np.broadcast_to(GREY, (len(flat), 3))
    return np.take(np.asarray(colour).reshape(-1, 3), flat, axis=0)


def _normals(frame: FusionFrame, depth: np.ndarray) -> np.ndarray:
    """[H, W, 3] world-frame unit normals of the depth surface, facing the camera: central
    differences (one-sided at the image border); zero where a pixel they use has no depth."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width]
    points = back_project(frame.intrinsics, u.ravel(), v.ravel(), depth.ravel())
    points = points.reshape(height, width, 3)
    has = depth > 0
    d_right, ok_right = _difference(points, has, axis=1)
    d_down, ok_down = _difference(points, has, axis=0)
    normal = np.cross(d_down, d_right)  # towards the camera for a fronto-parallel surface
    facing = np.where(np.einsum("hwc,hwc->hw", normal, points) > 0, -1.0, 1.0)
    normal *= (facing * (ok_right & ok_down))[..., None]
    length = np.linalg.norm(normal, axis=2, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    return normal @ np.linalg.inv(frame.world_to_camera[:3, :3]).T


def _difference(points: np.ndarray, has: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Differences of [H, W, 3] ``points`` along ``axis`` (central inside, one-sided at the two
    ends) and where both pixels used have depth."""
    after = np.take(points, np.r_[1 : points.shape[axis], points.shape[axis] - 1], axis=axis)
    before = np.take(points, np.r_[0, 0 : points.shape[axis] - 1], axis=axis)
    has_after = np.take(has, np.r_[1 : has.shape[axis], has.shape[axis] - 1], axis=axis)
    has_before = np.take(has, np.r_[0, 0 : has.shape[axis] - 1], axis=axis)
    return after - before, has_after & has_before
