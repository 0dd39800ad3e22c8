"""Files the command line reads and writes: depth PNGs (16-bit millimetres), ``.npy``, previews
and point clouds (PLY)."""

import os
from pathlib import Path

import numpy as np

from mvs2d_client.camera import back_project
from mvs2d_client.ply import GREY, PlyWriter
from mvs2d_client.png import encode_png


def _atomic_write(path: Path, data: bytes) -> None:
    temporary = path.with_name(path.name + ".partial")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def write_depth_png(path: str | Path, depth_m: np.ndarray) -> int:
    """16-bit PNG in millimetres, 0 = no depth; returns how many pixels were out of range."""
    mm = np.round(np.nan_to_num(depth_m, nan=-1) * 1000)
    invalid = (mm <= 0) | (mm > 65535)
    _atomic_write(Path(path), encode_png(np.where(invalid, 0, mm).astype(np.uint16)))
    return int(invalid.sum())


def write_npy(path: str | Path, values: np.ndarray) -> None:
    import io

    buffer = io.BytesIO()
    np.save(buffer, values.astype(np.float32))
    _atomic_write(Path(path), buffer.getvalue())


def colourise(depth: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """[h, w, 3] uint8 preview: near = yellow, far = dark blue (a perceptual-ish ramp)."""
    finite = depth[np.isfinite(depth) & (depth > 0)]
    low = float(np.percentile(finite, 2)) if low is None and finite.size else (low or 0.0)
    high = float(np.percentile(finite, 98)) if high is None and finite.size else (high or 1.0)
    t = np.clip((depth - low) / max(high - low, 1e-6), 0, 1)
    stops = np.array(
        [[253, 231, 37], [94, 201, 98], [33, 145, 140], [59, 82, 139], [68, 1, 84]], float
    )
    position = t * (len(stops) - 1)
    lower = np.floor(position).astype(int).clip(0, len(stops) - 2)
    fraction = (position - lower)[..., None]
    rgb = stops[lower] * (1 - fraction) + stops[lower + 1] * fraction
    return np.where(np.isfinite(depth)[..., None] & (depth > 0)[..., None], rgb, 0).astype(np.uint8)


def write_preview_png(path: str | Path, depth: np.ndarray) -> None:
    _atomic_write(Path(path), encode_png(colourise(depth)))


def write_ply(
    path: str | Path,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    colours: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    min_confidence: float = 0.0,
) -> int:
    """Binary PLY of the source frame back-projected in its camera frame (OpenCV axes);
    points with depth <= 0 or confidence below ``min_confidence`` are left out. Returns the count."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width]
    keep = np.isfinite(depth) & (depth > 0)
    if confidence is not None:
        keep &= confidence >= min_confidence
    points = back_project(np.asarray(intrinsics, np.float64), u[keep], v[keep], depth[keep])
    rgb = colours[keep] if colours is not None else np.broadcast_to(GREY, (len(points), 3))
    with PlyWriter(path) as ply:
        ply.add(points, rgb)
    return len(points)


def read_depth_png_mm(path: str | Path) -> np.ndarray:
    """A 16-bit millimetre depth PNG as metres (needs the ``images`` extra: Pillow)."""
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image, dtype=np.float64) / 1000.0


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file as [h, w, 3] uint8 RGB (needs Pillow)."""
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def image_size(path: str | Path) -> tuple[int, int]:
    """(height, width) of an image file in pixels (needs Pillow; reads the header only)."""
    from PIL import Image

    with Image.open(path) as image:
        return image.height, image.width
