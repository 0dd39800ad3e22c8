"""Pose noise: references' poses perturbed as real SLAM or ARKit poses are (the paper's robust
setting perturbs the reference poses only). Used by evaluation (``mvs2d-eval --pose-noise``) and
by training augmentation alike."""

import numpy as np


def random_rotation(degrees: float, rng: np.random.Generator) -> np.ndarray:
    """A [3, 3] rotation by exactly ``degrees`` about a uniformly random axis (Rodrigues)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(degrees)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def perturb_references(
    world_to_camera: np.ndarray, degrees: float, metres: float, rng: np.random.Generator
) -> np.ndarray:
    """Every reference camera (views 1..V-1) turned by ``degrees`` about a random axis through its
    centre and moved by ``metres`` in a random direction; the source (view 0) is kept.

    Args:
        world_to_camera: [V, 4, 4] float64 (metres).
    Returns:
        [V, 4, 4] float64, rigid.
    """
    perturbed = np.array(world_to_camera, dtype=np.float64)
    for view in range(1, len(perturbed)):
        rotation, translation = perturbed[view, :3, :3], perturbed[view, :3, 3]
        centre = -rotation.T @ translation
        direction = rng.normal(size=3)
        centre = centre + metres * direction / np.linalg.norm(direction)
        rotation = random_rotation(degrees, rng) @ rotation
        perturbed[view, :3, :3] = rotation
        perturbed[view, :3, 3] = -rotation @ centre
    return perturbed
