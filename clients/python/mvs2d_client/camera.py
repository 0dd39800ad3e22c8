"""Pinhole camera maths in numpy: pixels <-> camera frame <-> world frame.

Intrinsics [3, 3] in pixels with the service's origin (centre of the top-left pixel); extrinsics
[4, 4] world-to-camera, OpenCV axes (x right, y down, z forward).
"""

import numpy as np


def back_project(k: np.ndarray, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Camera-frame points [M, 3] of pixels ``u``, ``v`` [M] at z-depths ``depth`` [M]."""
    fx, fy, cx, cy, skew = k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    points = np.empty((len(y), 3))
    points[:, 2] = depth
    np.multiply(x, points[:, 2], out=points[:, 0])
    np.multiply(y, points[:, 2], out=points[:, 1])
    return points


def project(k: np.ndarray, camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates ``x``, ``y`` and z-depth ``z`` (each [M]) of camera-frame points
    [M, 3]; points with z <= 0 get finite but meaningless pixels (test ``z > 0``)."""
    z = camera[:, 2]
    x_over_z = camera[:, 0] / np.where(z > 0, z, 1.0)
    y_over_z = camera[:, 1] / np.where(z > 0, z, 1.0)
    return k[0, 0] * x_over_z + k[0, 1] * y_over_z + k[0, 2], k[1, 1] * y_over_z + k[1, 2], z


def to_world(world_to_camera: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """World points [M, 3] of camera-frame points [M, 3] (the exact inverse of the rotation)."""
    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
    return (camera - translation) @ np.linalg.inv(rotation).T


def to_camera(world_to_camera: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Camera-frame points [M, 3] of world points [M, 3]."""
    return world @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
