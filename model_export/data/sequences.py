"""Scan sequences of a synthetic room: a handheld camera panning along a wall, for the fusion
evaluation (``benchmarks/fusion.py``): the scene is known, so every view's depth is exact."""

import numpy as np
import torch

from model_export.data.render import Scene, render_view
from model_export.data.scenes import PlacementError, camera_group, is_free, room_scene
from model_export.data.synthetic import camera_effects

STEP_M = 0.05
"""Sideways step between frames (metres)."""
TURN_DEG = 2.5
"""Turn between frames (degrees, about the vertical)."""


def sequence_cameras(
    seed: int, frames: int, size: tuple[int, int]
) -> tuple[Scene, np.ndarray, np.ndarray]:
    """The room of ``seed`` and ``frames`` cameras: the training data's first camera, then steps
    of :data:`STEP_M` to its right turning :data:`TURN_DEG` each, centred on it.

    Returns: the scene, K [3, 3] at ``size`` (H, W), world-to-camera [F, 4, 4] (OpenCV, metres).
    Raises PlacementError where a camera would leave the room or enter the furniture.
    """
    rng = np.random.default_rng(seed)
    scene, layout = room_scene(rng, torch.Generator().manual_seed(seed))
    start = camera_group(rng, scene, layout, 1, size)
    first = start.world_to_camera[0].numpy()
    poses = []
    for i in range(frames):
        offset = i - (frames - 1) / 2
        turn = np.deg2rad(TURN_DEG * offset)
        about_z = np.array(
            [[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]]
        )
        camera_to_world = np.linalg.inv(first)
        rotation = about_z @ camera_to_world[:3, :3]
        position = camera_to_world[:3, 3] + camera_to_world[:3, 0] * STEP_M * offset
        if not is_free(position, layout):
            raise PlacementError(f"seed {seed}: frame {i} leaves the free space")
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation.T, -rotation.T @ position
        poses.append(pose)
    return scene, start.intrinsics[0].numpy().astype(np.float64), np.stack(poses)


def render_sequence(seed: int, frames: int, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """``images`` [F, H, W, 3] uint8 (with the training data's camera effects), ``depths``
    [F, H, W] z-depth (metres, 0 = no hit), ``intrinsics`` [3, 3], ``world_to_camera`` [F, 4, 4]."""
    scene, k, poses = sequence_cameras(seed, frames, size)
    rng, generator = np.random.default_rng(seed + 1), torch.Generator().manual_seed(seed + 1)
    images, depths = [], []
    for pose in poses:
        image, depth = render_view(
            scene,
            torch.tensor(k, dtype=torch.float32),
            torch.tensor(pose, dtype=torch.float32),
            size,
        )
        image = camera_effects(image, rng, generator)
        images.append((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
        depths.append(depth.numpy())
    return {
        "images": np.stack(images),
        "depths": np.stack(depths),
        "intrinsics": k,
        "world_to_camera": poses,
    }
