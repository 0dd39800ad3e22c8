"""Files the command line reads and writes: matrices as text, depth PNGs (16-bit millimetres),
``.npy``, previews and point clouds (PLY)."""

import os
from pathlib import Path

import numpy as np

from mvs2d_client.camera import back_project
from mvs2d_client.ply import GREY, PlyWriter
from mvs2d_client.png import encode_png


def read_numbers(path: str | Path) -> np.ndarray:
    """A text file of numbers, rows of equal length (a matrix, or several stacked) -> float64
    [rows, columns]. Raises ValueError naming the file where it holds anything else."""
    try:
        return np.loadtxt(path, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{path}: not rows of numbers ({err})") from None


def read_intrinsics(path: str | Path) -> np.ndarray:
    """Intrinsics [M, 3, 3] (pixels) of a text file: one 3x3 matrix, one 3x3 per view stacked,
    or one 4x4 whose top-left 3x3 is K (ScanNet's ``intrinsic_color.txt``)."""
    values = read_numbers(path)
    if values.shape == (4, 4):
        values = values[:3, :3]
    if values.shape[1] != 3 or values.shape[0] % 3:
        raise ValueError(
            f"{path}: expected a 3x3 or 4x4 matrix, got {values.shape} (or one 3x3 per view, "
            "stacked)"
        )
    return values.reshape(-1, 3, 3)


def atomic_write(path: Path, data: bytes) -> None:
    """``data`` into ``path`` by way of ``path.partial``: a reader never sees half a file."""
    temporary = path.with_name(path.name + ".partial")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def write_depth_png(path: str | Path, depth_m: np.ndarray) -> int:
    """16-bit PNG in millimetres, 0 = no depth; returns how many pixels were out of range."""
    mm = np.round(np.nan_to_num(depth_m, nan=-1) * 1000)
    invalid = (mm <= 0) | (mm > 65535)
    atomic_write(Path(path), encode_png(np.where(invalid, 0, mm).astype(np.uint16)))
    return int(invalid.sum())


def write_npy(path: str | Path, values: np.ndarray) -> None:
    import io

    buffer = io.BytesIO()
    np.save(buffer, values.astype(np.float32))
    atomic_write(Path(path), buffer.getvalue())


RAMP_STOPS = np.array([[253, 231, 37], [94, 201, 98], [33, 145, 140], [59, 82, 139], [68, 1, 84]])
"""The preview's colour ramp, near (yellow) to far (dark blue), at equal steps."""
RAMP_LEVELS = 1024


def _ramp() -> np.ndarray:
    """[RAMP_LEVELS, 3] uint8: the stops interpolated linearly."""
    position = np.linspace(0, len(RAMP_STOPS) - 1, RAMP_LEVELS)
    return np.stack(
        [np.interp(position, np.arange(len(RAMP_STOPS)), RAMP_STOPS[:, c]) for c in range(3)],
        axis=1,
    ).astype(np.uint8)


RAMP = _ramp()


def colourise(depth: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """[h, w, 3] uint8 preview of [h, w] ``depth``: ``low`` (default: the 2nd percentile) is
    yellow, ``high`` (the 98th) dark blue; no depth (<= 0, NaN) is black."""
    valid = np.isfinite(depth) & (depth > 0)
    finite = depth[valid]
    auto_low, auto_high = np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0)
    low = float(auto_low if low is None else low)
    high = float(auto_high if high is None else high)
    t = (np.where(valid, depth, low) - low) * ((RAMP_LEVELS - 1) / max(high - low, 1e-6))
    rgb = RAMP[np.clip(t, 0, RAMP_LEVELS - 1).astype(np.intp)]
    rgb[~valid] = 0
    return rgb


def write_preview_png(path: str | Path, depth: np.ndarray) -> None:
    atomic_write(Path(path), encode_png(colourise(depth)))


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
    keep = np.isfinite(depth) & (depth > 0)
    if confidence is not None:
        keep &= confidence >= min_confidence
    v, u = np.nonzero(keep)
    points = back_project(np.asarray(intrinsics, np.float64), u, v, depth[keep])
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
