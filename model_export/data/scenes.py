"""Random scenes and camera groups, deterministic from a seed.

Two kinds, mixed half and half:
- ``room``: an indoor room seen from inside (walls, floor, ceiling), furniture-like boxes and
  cylinders on the floor, small clutter on top of them;
- ``clutter``: objects floating at 1-6 m in front of a far background (in the spirit of DeMoN's
  Scenes11).
Cameras are grouped like handheld capture: a source view, and references 5-50 cm away whose
rotation relative to the source stays under ~15 degrees. World frame: z up, metres.
"""

from dataclasses import dataclass

import numpy as np
import torch

from model_export.data.render import Scene, cast_rays
from model_export.data.textures import photo_bank, procedural_texture

MAX_RELATIVE_ROTATION_DEG = 15.0
REFERENCE_JITTER_DEG = 5.0
"""How far (degrees) a reference's optical axis strays from the point the source looks at."""
MAX_PLACEMENT_ATTEMPTS = 2000


class PlacementError(RuntimeError):
    """No camera group fits this scene (the caller draws another scene)."""


BASELINE_RANGE_M = (0.05, 0.5)


@dataclass
class CameraGroup:
    """``intrinsics`` [V, 3, 3] at ``size`` (H, W); ``world_to_camera`` [V, 4, 4]; source first."""

    intrinsics: torch.Tensor
    world_to_camera: torch.Tensor
    size: tuple[int, int]


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def look_at(position: np.ndarray, forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera [4, 4] (OpenCV axes) of a camera at ``position`` facing ``forward``."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(f, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    camera_to_world = np.column_stack([right, down, f]) @ _axis_angle(np.array([0, 0, 1.0]), roll)
    extrinsics = np.eye(4)
    extrinsics[:3, :3] = camera_to_world.T
    extrinsics[:3, 3] = -camera_to_world.T @ position
    return extrinsics


class _SceneBuilder:
    """Collects primitives, then packs them into a :class:`Scene`."""

    def __init__(self, rng: np.random.Generator, generator: torch.Generator) -> None:
        self.rng = rng
        photos = photo_bank()
        count = int(rng.integers(6, 12))
        textures = []
        for _ in range(count):
            if rng.random() < 0.6:
                textures.append(photos[int(rng.integers(len(photos)))])
            else:
                textures.append(procedural_texture(rng, generator))
        self.textures = torch.stack(textures)
        self.boxes: list[tuple] = []
        self.cylinders: list[tuple] = []
        self.spheres: list[tuple] = []

    def texture(self) -> int:
        return int(self.rng.integers(len(self.textures)))

    def tint(self) -> np.ndarray:
        return self.rng.uniform(0.55, 1.0, size=3)

    def uv_scale(self, low: float = 0.3, high: float = 2.5) -> float:
        return float(np.exp(self.rng.uniform(np.log(low), np.log(high))))

    def box(self, center, half, rotation, inward=False, face_textures=None) -> None:
        faces = face_textures if face_textures is not None else [self.texture()] * 6
        self.boxes.append((center, half, rotation, inward, faces, self.tint(), self.uv_scale()))

    def cylinder(self, center, radius, half_height, rotation) -> None:
        faces = [self.texture(), self.texture(), self.texture()]
        self.cylinders.append(
            (center, radius, half_height, rotation, faces, self.tint(), self.uv_scale())
        )

    def sphere(self, center, radius) -> None:
        self.spheres.append((center, radius, self.texture(), self.tint(), self.uv_scale(0.1, 1.0)))

    def build(self) -> Scene:
        f = lambda rows, i, shape: torch.tensor(  # noqa: E731
            np.array([r[i] for r in rows], dtype=np.float32).reshape(len(rows), *shape)
        )
        g = lambda rows, i, shape: torch.tensor(  # noqa: E731
            np.array([r[i] for r in rows], dtype=np.int64).reshape(len(rows), *shape)
        )
        b, c, s = self.boxes, self.cylinders, self.spheres
        light = self.rng.normal(size=3)
        light[2] = abs(light[2]) + 0.5
        return Scene(
            box_center=f(b, 0, (3,)),
            box_half=f(b, 1, (3,)),
            box_rotation=f(b, 2, (3, 3)),
            box_inward=torch.tensor([r[3] for r in b], dtype=torch.bool),
            box_texture=g(b, 4, (6,)),
            box_tint=f(b, 5, (3,)),
            box_uv_scale=f(b, 6, ()),
            cyl_center=f(c, 0, (3,)),
            cyl_radius=f(c, 1, ()),
            cyl_half_height=f(c, 2, ()),
            cyl_rotation=f(c, 3, (3, 3)),
            cyl_texture=g(c, 4, (3,)),
            cyl_tint=f(c, 5, (3,)),
            cyl_uv_scale=f(c, 6, ()),
            sphere_center=f(s, 0, (3,)),
            sphere_radius=f(s, 1, ()),
            sphere_texture=g(s, 2, ()),
            sphere_tint=f(s, 3, (3,)),
            sphere_uv_scale=f(s, 4, ()),
            textures=self.textures,
            light=torch.tensor(light / np.linalg.norm(light), dtype=torch.float32),
            ambient=float(self.rng.uniform(0.35, 0.7)),
        )


def room_scene(rng: np.random.Generator, generator: torch.Generator) -> tuple[Scene, list]:
    """A room with furniture. Returns the scene and the obstacles' (x, y, radius) footprints."""
    builder = _SceneBuilder(rng, generator)
    size = np.array([rng.uniform(3, 8), rng.uniform(3, 8), rng.uniform(2.4, 3.2)])
    faces = [builder.texture() for _ in range(6)]
    builder.box(
        np.array([0, 0, size[2] / 2]), size / 2, np.eye(3), inward=True, face_textures=faces
    )
    footprints = []
    for _ in range(int(rng.integers(3, 10))):
        half = np.array([rng.uniform(0.15, 1.0), rng.uniform(0.15, 1.0), rng.uniform(0.2, 1.0)])
        x = rng.uniform(-size[0] / 2 + half[0], size[0] / 2 - half[0])
        y = rng.uniform(-size[1] / 2 + half[1], size[1] / 2 - half[1])
        if rng.random() < 0.75:
            builder.box(np.array([x, y, half[2]]), half, _rotation_z(rng.uniform(0, np.pi)))
            footprints.append((x, y, float(np.linalg.norm(half[:2]))))
            for _ in range(int(rng.integers(0, 3))):  # clutter on top
                small = rng.uniform(0.05, 0.2)
                top = np.array(
                    [x + rng.uniform(-0.5, 0.5) * half[0], y + rng.uniform(-0.5, 0.5) * half[1]]
                )
                if rng.random() < 0.5:
                    builder.sphere(np.array([*top, 2 * half[2] + small]), small)
                else:
                    builder.box(
                        np.array([*top, 2 * half[2] + small]),
                        np.full(3, small),
                        _rotation_z(rng.uniform(0, 3)),
                    )
        else:
            radius = rng.uniform(0.1, 0.5)
            builder.cylinder(np.array([x, y, half[2]]), radius, half[2], np.eye(3))
            footprints.append((x, y, radius))
    return builder.build(), [size, footprints]


def clutter_scene(rng: np.random.Generator, generator: torch.Generator) -> tuple[Scene, list]:
    """Objects at 1-6 m in front of the origin (looking along +x), before a far background."""
    builder = _SceneBuilder(rng, generator)
    depth = rng.uniform(6.5, 9.5)
    half = np.array([depth, rng.uniform(5, 9), rng.uniform(4, 7)])
    center = np.array([0.0, rng.uniform(-1, 1), rng.uniform(-1, 1)])
    builder.box(
        center, half, np.eye(3), inward=True, face_textures=[builder.texture() for _ in range(6)]
    )
    for _ in range(int(rng.integers(6, 16))):
        distance = rng.uniform(1.2, 6.0)
        direction = np.array([1.0, rng.uniform(-0.55, 0.55), rng.uniform(-0.4, 0.4)])
        position = direction / np.linalg.norm(direction) * distance
        extent = rng.uniform(0.1, 0.7)
        kind = rng.random()
        if kind < 0.5:
            builder.box(position, extent * rng.uniform(0.3, 1.0, size=3), _random_rotation(rng))
        elif kind < 0.75:
            builder.cylinder(position, extent * 0.6, extent, _random_rotation(rng))
        else:
            builder.sphere(position, extent * 0.8)
    return builder.build(), []


def _center_depth(scene: Scene, extrinsics: np.ndarray) -> float:
    rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
    origin = torch.tensor(-rotation.T @ translation, dtype=torch.float32)[None]
    direction = torch.tensor(rotation.T @ [0, 0, 1.0], dtype=torch.float32)[None]
    t = cast_rays(scene, origin, direction).t.item()
    return t if np.isfinite(t) else 3.0


def is_free(position: np.ndarray, layout: list) -> bool:
    """Whether a camera position is inside the room and clear of the furniture."""
    if not layout:
        return True
    size, footprints = layout
    if np.any(np.abs(position[:2]) > size[:2] / 2 - 0.3) or not 0.3 < position[2] < size[2] - 0.3:
        return False
    return all(np.hypot(position[0] - x, position[1] - y) > r + 0.35 for x, y, r in footprints)


def camera_group(
    rng: np.random.Generator,
    scene: Scene,
    layout: list,
    views: int,
    size: tuple[int, int],
    full_size: tuple[int, int] | None = None,
    origin: tuple[int, int] = (0, 0),
    focal_range: tuple[float, float] | None = None,
    pan_degrees: float | None = None,
) -> CameraGroup:
    """A source camera and ``views - 1`` references in handheld-capture geometry.

    ``full_size`` (H, W): the cameras are those of a ``full_size`` image, and each view is its
    ``size`` window whose top-left pixel is ``origin`` (y, x) of the full image (K's principal
    point shifted by ``origin``): full-resolution pixel scale at the window's cost.
    ``focal_range`` (low, high): the focal length is uniform in that range x the full width
    (None: 0.9 x U(0.9, 1.1) x the width). References look at the point the source looks at,
    turned by up to :data:`REFERENCE_JITTER_DEG`; with ``pan_degrees`` they look the source's
    way instead, turned by up to that many degrees, as a handheld camera that pans while it
    moves: less of the source is in their view. The draws from ``rng`` are the same with or
    without ``focal_range``; with ``pan_degrees`` the scene and the source are those without it
    (the references' rejected attempts, and so the later draws, can differ).
    """
    full_height, full_width = full_size or size
    focal = (
        0.9 * full_width * rng.uniform(0.9, 1.1)
        if focal_range is None
        else full_width * rng.uniform(*focal_range)
    )
    k = np.array(
        [
            [focal, 0, full_width / 2 * rng.uniform(0.97, 1.03) - 0.5 - origin[1]],
            [
                0,
                focal * rng.uniform(0.98, 1.02),
                full_height / 2 * rng.uniform(0.97, 1.03) - 0.5 - origin[0],
            ],
            [0, 0, 1],
        ]
    )
    for attempt in range(MAX_PLACEMENT_ATTEMPTS + 1):
        if attempt == MAX_PLACEMENT_ATTEMPTS:
            raise PlacementError("no free source position")
        if layout:
            room = layout[0]
            position = np.array(
                [*(rng.uniform(-0.5, 0.5, 2) * (room[:2] - 0.8)), rng.uniform(0.8, 2.0)]
            )
            yaw, pitch = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(-35, 10))
        else:
            position = rng.normal(scale=0.2, size=3)
            yaw, pitch = rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2)
        if is_free(position, layout):
            break
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    source = look_at(position, forward, np.deg2rad(rng.uniform(-5, 5)))
    target = position + forward * _center_depth(scene, source)
    extrinsics = [source]
    attempts = 0
    while len(extrinsics) < views:
        attempts += 1  # near a wall, shrink the baselines until references fit in the room
        if attempts > MAX_PLACEMENT_ATTEMPTS:
            raise PlacementError("no free reference position")
        direction = rng.normal(size=3)
        low, high = BASELINE_RANGE_M
        baseline = rng.uniform(low, max(low, high * 0.99 ** (attempts // 10)))
        ref_position = position + direction / np.linalg.norm(direction) * baseline
        axis = rng.normal(size=3)
        if pan_degrees is None:  # converging on the point the source looks at
            gaze = _axis_angle(axis, np.deg2rad(rng.uniform(0, REFERENCE_JITTER_DEG))) @ (
                target - ref_position
            )
        else:  # the source's direction, turned about an axis across it
            gaze = (
                _axis_angle(np.cross(forward, axis), np.deg2rad(rng.uniform(0, pan_degrees)))
                @ forward
            )
        candidate = look_at(ref_position, gaze, np.deg2rad(rng.uniform(-3, 3)))
        relative = candidate[:3, :3] @ source[:3, :3].T
        angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
        if angle <= MAX_RELATIVE_ROTATION_DEG and is_free(ref_position, layout):
            extrinsics.append(candidate)
    return CameraGroup(
        intrinsics=torch.tensor(np.repeat(k[None], views, 0), dtype=torch.float32),
        world_to_camera=torch.tensor(np.stack(extrinsics), dtype=torch.float64),
        size=size,
    )
