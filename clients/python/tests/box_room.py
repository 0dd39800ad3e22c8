"""A scene with exactly known geometry for the fusion tests: a box-shaped room with a cube on
its floor, ray-cast in numpy (world z up, metres), seen by a camera panning along a wall."""

import numpy as np

ROOM = (np.array([-2.0, -1.5, 0.0]), np.array([2.0, 1.5, 2.5]))
CUBE = (np.array([-0.4, 0.4, 0.0]), np.array([0.4, 1.2, 0.8]))
SIZE = (48, 64)
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def camera_to_world(frames: int) -> np.ndarray:
    """[F, 4, 4] OpenCV-axes poses: a camera 1.4 m high at y = -1.2, stepping 8 cm along x and
    turning 2 degrees per frame, looking at the far wall (+y) and slightly down."""
    poses = []
    for i in range(frames):
        yaw = np.deg2rad(-10 + 2 * i)
        forward = np.array([np.sin(yaw), np.cos(yaw), -0.25])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, down, forward], axis=1)
        pose[:3, 3] = [-0.8 + 0.08 * i, -1.2, 1.4]
        poses.append(pose)
    return np.stack(poses)


def intrinsics(scale: int = 1) -> np.ndarray:
    """[3, 3] K for frames ``scale`` times :data:`SIZE` (the same field of view)."""
    k = K.copy()
    k[:2, :2] *= scale
    k[:2, 2] = (k[:2, 2] + 0.5) * scale - 0.5
    return k


def render_depth(pose: np.ndarray, scale: int = 1) -> np.ndarray:
    """[H, W] z-depth (metres) of the room and cube from camera-to-world ``pose``, at ``scale``
    times :data:`SIZE`."""
    height, width = SIZE[0] * scale, SIZE[1] * scale
    v, u = np.mgrid[0:height, 0:width]
    k = intrinsics(scale)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ np.linalg.inv(k).T  # z = 1
    directions = rays @ pose[:3, :3].T
    origin = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        exits = np.where(directions > 0, ROOM[1] - origin, ROOM[0] - origin) / directions
        t = np.nanmin(np.where(exits > 0, exits, np.inf), axis=1)  # leaving the room
        low, high = (CUBE[0] - origin) / directions, (CUBE[1] - origin) / directions
    near = np.nanmax(np.minimum(low, high), axis=1)
    far = np.nanmin(np.maximum(low, high), axis=1)
    hits_cube = (near <= far) & (near > 0)
    t = np.where(hits_cube, np.minimum(t, near), t)
    return t.reshape(height, width)  # the rays have camera z = 1, so t is the z-depth


def render_texture(pose: np.ndarray, depth: np.ndarray, scale: int = 1) -> np.ndarray:
    """[H, W, 3] uint8 image of the surfaces' texture (a function of the world point, so every
    view sees the same texture where it sees the same point) through ``depth`` from ``pose``."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ np.linalg.inv(intrinsics(scale)).T
    points = (rays * depth.reshape(-1, 1)) @ pose[:3, :3].T + pose[:3, 3]
    x, y, z = points.T
    level = (
        128 + 60 * np.sin(17 * x + 5 * z) * np.cos(13 * y - 7 * z) + 50 * np.sin(29 * (x + y + z))
    )
    grey = np.clip(level, 0, 255).reshape(height, width)
    return np.repeat(grey[..., None], 3, axis=2).astype(np.uint8)


def surface_distance(points: np.ndarray) -> np.ndarray:
    """[M] distance (metres) of world points [M, 3] to the nearest wall, floor, ceiling or cube
    face (points inside the room, outside the cube)."""
    to_walls = np.minimum(points - ROOM[0], ROOM[1] - points).min(axis=1)
    outside = np.maximum(np.maximum(CUBE[0] - points, points - CUBE[1]), 0)
    to_cube = np.linalg.norm(outside, axis=1)
    inside_cube = np.all((points > CUBE[0]) & (points < CUBE[1]), axis=1)
    depth_in_cube = np.minimum(points - CUBE[0], CUBE[1] - points).min(axis=1)
    return np.minimum(np.abs(to_walls), np.where(inside_cube, depth_in_cube, to_cube))


def colour(shape: tuple[int, int]) -> np.ndarray:
    """[H, W, 3] uint8: a gradient (the tests check colours are carried, not their values)."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return np.stack([u * 255 // shape[1], v * 255 // shape[0], np.full(shape, 128)], -1).astype(
        np.uint8
    )
