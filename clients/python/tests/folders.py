"""Sequences the client tests write from the sample scene (``examples/room``): a small
ScanNet-style folder, and the scene's COLMAP model at a chosen scale."""

import shutil
from pathlib import Path

import numpy as np
from conftest import EXAMPLE
from PIL import Image

FRAMES = ("000000", "000001", "000002")
SIZE = (120, 160)
"""(height, width) of the written frames: the sample scene's 480x640 scaled by 1/4."""


def make_scannet_folder(root: Path) -> Path:
    """Three frames of the sample scene at 160x120 (camera-to-world poses), GT depth for all."""
    for sub in ("rgb", "pose", "depth"):
        (root / sub).mkdir(parents=True)
    for stem in FRAMES:
        with Image.open(EXAMPLE / "rgb" / f"{stem}.jpg") as image:
            image.resize(SIZE[::-1], Image.Resampling.BOX).save(
                root / "rgb" / f"{stem}.jpg", quality=95
            )
        shutil.copy(EXAMPLE / "pose" / f"{stem}.txt", root / "pose" / f"{stem}.txt")
        with Image.open(EXAMPLE / "depth" / f"{stem}.png") as depth:
            depth.resize(SIZE[::-1], Image.Resampling.NEAREST).save(root / "depth" / f"{stem}.png")
    k = np.loadtxt(EXAMPLE / "intrinsics.txt") * [[0.25], [0.25], [1]]  # for 160x120
    np.savetxt(root / "intrinsics.txt", k)
    return root


SAMPLE_METRES_PER_UNIT = 0.05
"""The unit of the sample scene's COLMAP model (``examples/room/colmap``)."""


def colmap_model(root: Path, units_per_metre: float, with_points: bool = True) -> Path:
    """The sample scene's COLMAP model rescaled to 1/``units_per_metre`` m per unit, its images
    and depth maps renamed with a space (``view 000000.jpg``, ``depth/view 000000.png``), and
    without ``points3D.txt`` unless ``with_points``."""
    factor = units_per_metre * SAMPLE_METRES_PER_UNIT
    source = EXAMPLE / "colmap"
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    for image in (EXAMPLE / "rgb").glob("*.jpg"):
        shutil.copy(image, root / "images" / f"view {image.name}")
        shutil.copy(
            EXAMPLE / "depth" / f"{image.stem}.png", root / "depth" / f"view {image.stem}.png"
        )
    shutil.copy(source / "cameras.txt", root / "cameras.txt")
    images = (source / "images.txt").read_text().splitlines()
    data = [i for i, line in enumerate(images) if not line.startswith("#")]
    for i in data[::2]:  # image lines: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME
        fields = images[i].split()
        fields[5:8] = [repr(float(v) * factor) for v in fields[5:8]]
        fields[9] = f"view {fields[9]}"
        images[i] = " ".join(fields)
    (root / "images.txt").write_text("\n".join(images) + "\n")
    if with_points:
        points = (source / "points3D.txt").read_text().splitlines()
        for i, line in enumerate(points):
            if not line.startswith("#"):  # POINT3D_ID X Y Z R G B ERROR TRACK[]
                fields = line.split()
                fields[1:4] = [repr(float(v) * factor) for v in fields[1:4]]
                points[i] = " ".join(fields)
        (root / "points3D.txt").write_text("\n".join(points) + "\n")
    return root
