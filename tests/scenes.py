"""Small random but geometrically sensible scenes for shape and consistency tests."""

import numpy as np
import torch


def random_scene(
    height: int, width: int, references: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(source [1,3,H,W], references [1,N,3,H,W], intrinsics [1,N+1,3,3], ref_from_source [1,N,4,4])
    with ScanNet-like intrinsics and references 5-30 cm away, rotated by up to ~6 degrees."""
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(rng.random((references + 1, 3, height, width), dtype=np.float32))
    f = 0.9 * width
    k = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1]], dtype=np.float32)
    intrinsics = np.repeat(k[None], references + 1, axis=0)
    transforms = []
    for _ in range(references):
        axis = rng.normal(size=3)
        angle = np.deg2rad(rng.uniform(-6, 6))
        rotation = _axis_angle(axis / np.linalg.norm(axis), angle)
        t = rng.normal(size=3)
        t *= rng.uniform(0.05, 0.3) / np.linalg.norm(t)
        transform = np.eye(4)
        transform[:3, :3], transform[:3, 3] = rotation, t
        transforms.append(transform)
    return (
        images[None, 0],
        images[None, 1:],
        torch.from_numpy(intrinsics)[None],
        torch.from_numpy(np.stack(transforms).astype(np.float32))[None],
    )


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross
