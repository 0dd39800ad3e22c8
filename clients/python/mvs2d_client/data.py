"""Sequences on disk (ScanNet-style folders, COLMAP text models), reference choice, and writers.

Poses are returned as given (the caller names the convention: exports differ); COLMAP models are
world-to-camera by definition. Intrinsics follow the service's convention: origin at the centre
of the top-left pixel (COLMAP's origin is that pixel's corner, so its principal point moves by
-0.5).
"""

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs2d_client.png import encode_png


@dataclass
class Frame:
    """One view: ``image`` path, ``intrinsics`` [3, 3], ``pose`` [4, 4], optional GT ``depth`` path."""

    name: str
    image: Path
    intrinsics: np.ndarray
    pose: np.ndarray
    depth: Path | None = None


def read_scannet_folder(folder: str | Path) -> list[Frame]:
    """``rgb/*.jpg``, ``pose/*.txt`` (4x4), ``intrinsics.txt`` (3x3 or 4x4), optional ``depth/*.png``."""
    root = Path(folder)
    k = np.loadtxt(root / "intrinsics.txt")[:3, :3]
    frames = []
    for image in sorted((root / "rgb").glob("*.jpg")):
        pose_file = root / "pose" / f"{image.stem}.txt"
        if not pose_file.is_file():
            raise FileNotFoundError(f"{image.name} has no pose file {pose_file}")
        pose = np.loadtxt(pose_file)
        if pose.shape != (4, 4):
            raise ValueError(f"{pose_file}: expected a 4x4 matrix, got shape {pose.shape}")
        depth = root / "depth" / f"{image.stem}.png"
        frames.append(Frame(image.stem, image, k, pose, depth if depth.is_file() else None))
    if not frames:
        raise FileNotFoundError(f"no rgb/*.jpg in {root}")
    return frames


def _quaternion_to_rotation(w: float, x: float, y: float, z: float) -> np.ndarray:
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_colmap_text(model_folder: str | Path, image_folder: str | Path) -> list[Frame]:
    """``cameras.txt`` + ``images.txt`` of a COLMAP text model; poses are world-to-camera.

    Camera models PINHOLE, SIMPLE_PINHOLE and OPENCV (refused unless its distortion is zero).
    """
    root = Path(model_folder)
    cameras = {}
    for line in _data_lines(root / "cameras.txt"):
        parts = line.split()
        camera_id, model, params = parts[0], parts[1], [float(v) for v in parts[4:]]
        if model == "PINHOLE":
            fx, fy, cx, cy = params
        elif model == "SIMPLE_PINHOLE":
            (fx, cx, cy), fy = params, params[0]
        elif model == "OPENCV":
            fx, fy, cx, cy, *distortion = params
            if any(abs(d) > 0 for d in distortion):
                raise ValueError(
                    f"camera {camera_id}: OPENCV distortion {distortion} is not zero; undistort first"
                )
        else:
            raise ValueError(
                f"camera {camera_id}: model {model} is not supported (PINHOLE, SIMPLE_PINHOLE, OPENCV)"
            )
        cameras[camera_id] = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
    lines = _data_lines(root / "images.txt")
    frames = []
    for line in lines[::2]:  # every image line is followed by its 2-D points line
        parts = line.split()
        qw, qx, qy, qz, tx, ty, tz = (float(v) for v in parts[1:8])
        pose = np.eye(4)
        pose[:3, :3] = _quaternion_to_rotation(qw, qx, qy, qz)
        pose[:3, 3] = (tx, ty, tz)
        name = parts[9]
        frames.append(Frame(Path(name).stem, Path(image_folder) / name, cameras[parts[8]], pose))
    return frames


def _data_lines(path: Path) -> list[str]:
    """Lines of a COLMAP text file without comments; an image's empty points line is kept."""
    lines = path.read_text().splitlines()
    return [line for line in lines if not line.startswith("#")]


def camera_centres(poses: np.ndarray, pose_convention: str) -> tuple[np.ndarray, np.ndarray]:
    """World positions [V, 3] and camera-to-world rotations [V, 3, 3] of poses [V, 4, 4]."""
    c2w = np.linalg.inv(poses) if pose_convention == "world_to_camera" else np.asarray(poses)
    return c2w[:, :3, 3], c2w[:, :3, :3]


def choose_references(
    poses: np.ndarray,
    index: int,
    pose_convention: str,
    count: int = 2,
    baseline: tuple[float, float] = (0.05, 0.6),
    max_angle_deg: float = 20.0,
    target_baseline: float = 0.2,
) -> list[int]:
    """Indices of up to ``count`` frames whose baseline to frame ``index`` lies in ``baseline``
    (pose units) and whose rotation differs by at most ``max_angle_deg``, those nearest
    ``target_baseline`` first (the kind of spacing MVS2D's ScanNet triples have)."""
    centres, rotations = camera_centres(np.asarray(poses, dtype=float), pose_convention)
    distance = np.linalg.norm(centres - centres[index], axis=1)
    relative = np.einsum("ij,vjk->vik", rotations[index].T, rotations)
    angle = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    ok = (distance >= baseline[0]) & (distance <= baseline[1]) & (angle <= max_angle_deg)
    ok[index] = False
    candidates = np.flatnonzero(ok)
    return [
        int(i)
        for i in candidates[np.argsort(np.abs(distance[candidates] - target_baseline))][:count]
    ]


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
    k_inv = np.linalg.inv(intrinsics)
    pixels = np.stack([u[keep], v[keep], np.ones(keep.sum())], axis=1)
    points = (pixels @ k_inv.T) * depth[keep][:, None]
    rgb = colours[keep] if colours is not None else np.full((len(points), 3), 200, np.uint8)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode()
    record = np.zeros(len(points), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    record["xyz"], record["rgb"] = points, rgb
    _atomic_write(Path(path), header + record.tobytes())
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
