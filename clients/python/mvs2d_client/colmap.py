"""COLMAP text models (``cameras.txt``, ``images.txt``, ``points3D.txt``) as a :class:`Scene`.

COLMAP poses are world-to-camera (OpenCV axes) and up to scale: the scene carries the unit scale
it is given, or the one ``auto`` estimates from the depths of the sparse points each image
observes. COLMAP's pixel origin is the corner of the top-left pixel; the service's is that pixel's
centre, so the principal point moves by -0.5.
"""

from pathlib import Path

import numpy as np

from mvs2d_client.scale import UnitScale, auto_unit_scale, given_unit_scale
from mvs2d_client.scene import Frame, Scene, depth_map_of, intrinsics_problem

CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV")


def read_colmap_text(
    model_folder: str | Path,
    image_folder: str | Path,
    unit_scale: float | str | None = None,
    depth_folder: str | Path | None = None,
) -> Scene:
    """The frames of a COLMAP text model, ordered by image name.

    Args:
        model_folder: holds ``cameras.txt``, ``images.txt`` and (for ``auto``) ``points3D.txt``.
        image_folder: where the image names of ``images.txt`` are (they may hold spaces and
            sub-folders).
        unit_scale: metres per model unit, ``"auto"`` (from the sparse points), or None: the
            scene stays up to scale and :meth:`Scene.metres_per_unit` refuses.
        depth_folder: ground-truth depth maps ``<image stem>.png`` (16-bit millimetres, metric),
            where present.
    """
    root = Path(model_folder)
    cameras = _read_cameras(root / "cameras.txt")
    lines = _data_lines(root / "images.txt")
    frames, image_ids = [], []
    for line in lines[::2]:  # every image line is followed by its 2-D points line
        parts = line.split(maxsplit=9)
        if len(parts) != 10:
            raise ValueError(f"{root / 'images.txt'}: malformed image line {line!r}")
        qw, qx, qy, qz, tx, ty, tz = (float(v) for v in parts[1:8])
        pose = np.eye(4)
        pose[:3, :3] = _quaternion_to_rotation(qw, qx, qy, qz)
        pose[:3, 3] = (tx, ty, tz)
        if parts[8] not in cameras:
            raise ValueError(f"image {parts[9]!r}: camera {parts[8]} is not in cameras.txt")
        stem = Path(parts[9]).stem
        depth = depth_map_of(depth_folder, stem)
        frames.append(Frame(stem, Path(image_folder) / parts[9], cameras[parts[8]], pose, depth))
        image_ids.append(int(parts[0]))
    observed = _observed_depths(root / "points3D.txt", dict(zip(image_ids, frames, strict=True)))
    for frame, depths in zip(frames, (observed.get(i) for i in image_ids), strict=True):
        frame.point_depths = depths
    order = sorted(range(len(frames)), key=lambda i: str(frames[i].image))
    scene = Scene([frames[i] for i in order], "world_to_camera", _scale(unit_scale, frames, root))
    scene.check_names()
    return scene


def _scale(value: float | str | None, frames: list[Frame], root: Path) -> UnitScale | None:
    if value is None:
        return None
    if value == "auto":
        depths = [f.point_depths for f in frames if f.point_depths is not None]
        return auto_unit_scale(
            np.concatenate(depths) if depths else np.zeros(0), f"{root / 'points3D.txt'}"
        )
    return given_unit_scale(float(value))


def _read_cameras(path: Path) -> dict[str, np.ndarray]:
    """Camera id -> [3, 3] intrinsics with the service's pixel origin."""
    cameras = {}
    for line in _data_lines(path):
        if not line.strip():
            continue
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
                f"camera {camera_id}: model {model} is not supported ({', '.join(CAMERA_MODELS)})"
            )
        k = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
        problem = intrinsics_problem(k)
        if problem:
            raise ValueError(f"{path}: camera {camera_id}: {problem}")
        cameras[camera_id] = k
    return cameras


def _observed_depths(path: Path, frames: dict[int, Frame]) -> dict[int, np.ndarray]:
    """Image id -> z-depths [M] (model units) of the points of ``points3D.txt`` whose tracks name
    that image; empty when the file is missing."""
    if not path.is_file():
        return {}
    xyz, observers = _read_points3d(path)
    by_image: dict[int, list[int]] = {}
    for point, images in enumerate(observers):
        for image_id in images:
            by_image.setdefault(image_id, []).append(point)
    depths = {}
    for image_id, indices in by_image.items():
        if image_id in frames:
            pose = frames[image_id].pose
            depths[image_id] = xyz[indices] @ pose[2, :3] + pose[2, 3]
    return depths


def depths_in_view(
    points3d: str | Path,
    world_to_camera: np.ndarray,
    intrinsics: np.ndarray,
    size: tuple[int, int],
) -> np.ndarray:
    """z-depths [M] (model units) of the points of a ``points3D.txt`` that lie in front of a camera
    and project into its image: for a view the model does not hold (``mvs2d-client depth``).

    Args:
        world_to_camera: [4, 4], OpenCV axes, model units.
        intrinsics: [3, 3] with the service's pixel origin; size: (height, width) in pixels.
    """
    xyz, _ = _read_points3d(Path(points3d))
    camera = xyz @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    ahead = camera[:, 2] > 0
    pixels = camera[ahead] @ np.asarray(intrinsics, dtype=np.float64).T
    u, v = pixels[:, 0] / pixels[:, 2], pixels[:, 1] / pixels[:, 2]
    height, width = size
    inside = (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    return camera[ahead][inside, 2]


def _read_points3d(path: Path) -> tuple[np.ndarray, list[list[int]]]:
    """``points3D.txt``: positions [P, 3] (model units) and, per point, the ids of the images in
    its track."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such points3D.txt")
    points, observers = [], []
    for line in _data_lines(path):
        parts = line.split()
        if len(parts) < 8:
            continue
        points.append([float(v) for v in parts[1:4]])
        observers.append([int(v) for v in parts[8::2]])  # track: (IMAGE_ID, POINT2D_IDX) pairs
    return np.asarray(points, dtype=np.float64).reshape(-1, 3), observers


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


def _data_lines(path: Path) -> list[str]:
    """Lines of a COLMAP text file without comments; an image's empty points line is kept."""
    lines = path.read_text().splitlines()
    return [line for line in lines if not line.startswith("#")]
