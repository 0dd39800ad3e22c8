"""Surface textures: public-domain / CC0 photos bundled with scikit-image, and procedural ones.

Photos come from scikit-image's package data only (no download). Its stereo pair
(``motorcycle_*``) and images with no texture worth matching are left out.
"""

from functools import cache
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

TEXTURE_SIZE = 256
PHOTOS: tuple[str, ...] = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "cell.png",
    "chelsea.png",
    "coffee.png",
    "coins.png",
    "color.png",
    "grass.png",
    "gravel.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "moon.png",
    "page.png",
    "retina.jpg",
    "rocket.jpg",
    "text.png",
    "microaneurysms.png",
)


@cache
def photo_bank() -> torch.Tensor:
    """[P, 3, S, S] float32 in [0, 1]: each photo resized (area) to S x S, grey ones as RGB."""
    import cv2
    import skimage

    folder = Path(skimage.__file__).parent / "data"
    bank = []
    for name in PHOTOS:
        image = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"scikit-image's bundled photo {name} is missing from {folder}")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        image = cv2.resize(image, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
        bank.append(torch.from_numpy(image).permute(2, 0, 1).float() / 255.0)
    return torch.stack(bank)


def procedural_texture(rng: np.random.Generator, generator: torch.Generator) -> torch.Tensor:
    """[3, S, S] in [0, 1]: multi-octave value noise, stripes or checkers in random colours."""
    size = TEXTURE_SIZE
    kind = rng.integers(3)
    colours = torch.from_numpy(rng.random((2, 3), dtype=np.float32)).reshape(2, 3, 1, 1)
    if kind == 0:
        pattern = torch.zeros(1, 1, size, size)
        for octave in range(int(rng.integers(2, 6))):
            cells = 4 * 2**octave
            noise = torch.rand(1, 1, cells, cells, generator=generator)
            pattern += (
                F.interpolate(noise, size=(size, size), mode="bicubic", align_corners=False)
                / 2**octave
            )
        pattern = (pattern - pattern.min()) / (pattern.max() - pattern.min() + 1e-6)
    else:
        coords = torch.arange(size, dtype=torch.float32) / size
        y, x = torch.meshgrid(coords, coords, indexing="ij")
        frequency = float(rng.integers(2, 12))
        angle = float(rng.uniform(0, np.pi))
        if kind == 1:
            phase = (x * np.cos(angle) + y * np.sin(angle)) * frequency
            pattern = (0.5 + 0.5 * torch.sin(2 * np.pi * phase))[None, None]
        else:
            pattern = (((x * frequency).floor() + (y * frequency).floor()) % 2)[None, None]
        pattern = pattern + 0.15 * torch.rand(1, 1, size, size, generator=generator)
        pattern = pattern.clamp(0, 1)
    texture = colours[0] * (1 - pattern[0]) + colours[1] * pattern[0]
    return texture.clamp(0, 1)
