"""Posed frames on disk (ScanNet-style folders; COLMAP models in :mod:`mvs2d_client.colmap`),
what their poses mean, and the choice of references for each frame.

Poses are kept as given, in the scene's ``pose_convention`` and unit (``unit_scale``: metres per
pose unit). Intrinsics follow the service's convention: origin at the centre of the top-left pixel.
Frames are ordered by image name.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs2d_client.data import read_intrinsics, read_numbers
from mvs2d_client.scale import UnitScale, given_unit_scale

POSE_CONVENTIONS = ("world_to_camera", "camera_to_world")
AXES = ("opencv", "opengl")
REFERENCE_BASELINE_M = (0.05, 0.6)
"""Baselines (metres) a reference may have to its source: MVS2D's ScanNet triples are 0.1-0.5 m."""
TARGET_BASELINE_M = 0.2
MAX_REFERENCE_ANGLE_DEG = 20.0
ORTHONORMAL_TOLERANCE = 1e-3
"""The most a pose's rotation may be off orthonormal (max abs of R^T R - I), as the service says."""
LAST_ROW_TOLERANCE = 1e-9
"""The most a pose's last row may be off (0, 0, 0, 1) (max abs), as the service says."""


@dataclass
class Frame:
    """One view: ``image`` path, ``intrinsics`` [3, 3] (pixels), ``pose`` [4, 4] (the scene's
    convention and unit), optional ground-truth ``depth`` PNG (16-bit millimetres, metric) and
    ``point_depths`` [M]: z-depths (pose units) of the sparse points it observes (COLMAP)."""

    name: str
    image: Path
    intrinsics: np.ndarray
    pose: np.ndarray
    depth: Path | None = None
    point_depths: np.ndarray | None = None


@dataclass
class Scene:
    """The frames of one sequence and what their poses mean (``unit_scale`` None: up to scale,
    no scale given)."""

    frames: list[Frame]
    pose_convention: str
    unit_scale: UnitScale | None

    @property
    def poses(self) -> np.ndarray:
        """[V, 4, 4] float64, in frame order."""
        return np.stack([frame.pose for frame in self.frames]).astype(np.float64)

    def metres_per_unit(self) -> float:
        """The unit scale; refuses a scene whose poses are up to scale and that was given none."""
        if self.unit_scale is None:
            raise ValueError(
                "these poses are up to scale (COLMAP/SfM): give a unit scale in metres per unit, "
                "or 'auto' to estimate one from the model's sparse points"
            )
        return self.unit_scale.metres_per_unit

    def check_names(self) -> None:
        """Refuses two frames with one name: their outputs would overwrite each other."""
        seen: dict[str, Path] = {}
        for frame in self.frames:
            if frame.name in seen:
                raise ValueError(
                    f"frames {seen[frame.name]} and {frame.image} share the name {frame.name!r}"
                )
            seen[frame.name] = frame.image


def intrinsics_problem(k: np.ndarray) -> str | None:
    """Why [3, 3] ``k`` cannot be a pinhole camera (the service refuses it for every frame that
    uses it), or None: finite, focal lengths > 0, last row (0, 0, 1)."""
    if not np.all(np.isfinite(k)):
        return "holds NaN or Inf"
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        return f"focal lengths must be > 0, got fx={k[0, 0]:g}, fy={k[1, 1]:g}"
    if not np.allclose(k[2], (0, 0, 1)):
        return f"last row must be (0, 0, 1), got {k[2].tolist()}"
    return None


def depth_map_of(folder: str | Path | None, stem: str) -> Path | None:
    """``folder/<stem>.png`` where it exists."""
    if folder is None:
        return None
    path = Path(folder) / f"{stem}.png"
    return path if path.is_file() else None


def read_scannet_folder(
    folder: str | Path,
    pose_convention: str,
    unit_scale: float = 1.0,
    depth_folder: str | Path | None = None,
) -> Scene:
    """``rgb/*.jpg``, ``pose/<stem>.txt`` (4x4), ``intrinsics.txt`` (3x3 or 4x4), and ground-truth
    depth in ``depth_folder`` (default ``depth/``) where present. The pose convention is the
    caller's to give (exports differ); ``unit_scale`` is metres per pose unit (1: metric)."""
    if pose_convention not in POSE_CONVENTIONS:
        raise ValueError(
            f"pose convention must be one of {POSE_CONVENTIONS}, got {pose_convention!r}"
        )
    root = Path(folder)
    depths = root / "depth" if depth_folder is None else Path(depth_folder)
    k = read_intrinsics(root / "intrinsics.txt")
    if len(k) != 1:
        raise ValueError(
            f"{root / 'intrinsics.txt'}: expected one 3x3 or 4x4 matrix for every frame, got "
            f"{len(k)} stacked"
        )
    k = k[0]
    problem = intrinsics_problem(k)
    if problem:
        raise ValueError(f"{root / 'intrinsics.txt'}: {problem}")
    frames = []
    for image in sorted((root / "rgb").glob("*.jpg")):
        pose_file = root / "pose" / f"{image.stem}.txt"
        if not pose_file.is_file():
            raise FileNotFoundError(f"{image.name} has no pose file {pose_file}")
        pose = read_numbers(pose_file)
        if pose.shape != (4, 4):
            raise ValueError(f"{pose_file}: expected a 4x4 matrix, got shape {pose.shape}")
        frames.append(Frame(image.stem, image, k, pose, depth_map_of(depths, image.stem)))
    if not frames:
        raise FileNotFoundError(f"no rgb/*.jpg in {root}")
    how = "metric poses" if unit_scale == 1 else "given"
    return Scene(frames, pose_convention, given_unit_scale(unit_scale, how))


def _pose_measures(poses: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per pose of [V, 4, 4]: finite, last-row error, orthonormality error, determinant (the
    non-finite ones measured as the identity)."""
    poses = np.asarray(poses, dtype=np.float64)
    finite = np.isfinite(poses).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], poses, np.eye(4))
    last_row = np.abs(safe[:, 3] - (0, 0, 0, 1)).max(axis=1)
    rotations = safe[:, :3, :3]
    orthonormal = np.abs(np.swapaxes(rotations, 1, 2) @ rotations - np.eye(3)).max(axis=(1, 2))
    return finite, last_row, orthonormal, np.linalg.det(rotations)


def usable_poses(poses: np.ndarray) -> np.ndarray:
    """[V] bool: which poses of [V, 4, 4] place a camera (:func:`pose_problems` is None)."""
    return _usable(*_pose_measures(poses))


def _usable(
    finite: np.ndarray, last_row: np.ndarray, orthonormal: np.ndarray, determinant: np.ndarray
) -> np.ndarray:
    """[V] bool from :func:`_pose_measures`."""
    return (
        finite
        & (last_row <= LAST_ROW_TOLERANCE)
        & (orthonormal <= ORTHONORMAL_TOLERANCE)
        & (determinant >= 0)
    )


def pose_problems(poses: np.ndarray) -> list[str | None]:
    """Per pose of [V, 4, 4], why it cannot place its camera, or None: the service's rule (finite,
    last row (0, 0, 0, 1), rotation orthonormal within 1e-3 and not a reflection). ScanNet writes
    ``-inf`` where its tracking was lost."""
    measures = _pose_measures(poses)
    finite, last_row, orthonormal, determinant = measures
    problems: list[str | None] = []
    for view, usable in enumerate(_usable(*measures)):
        if usable:
            problems.append(None)
        elif not finite[view]:
            problems.append("holds NaN or Inf (ScanNet writes -inf where tracking was lost)")
        elif last_row[view] > LAST_ROW_TOLERANCE:
            problems.append(
                f"last row must be (0, 0, 0, 1), got {np.asarray(poses)[view, 3].tolist()}"
            )
        elif orthonormal[view] > ORTHONORMAL_TOLERANCE:
            error = orthonormal[view]
            problems.append(f"rotation is not orthonormal (max |R^T R - I| = {error:.3g})")
        else:
            problems.append(f"rotation has determinant {determinant[view]:.3g} (a reflection)")
    return problems


def neighbour_geometry(
    poses: np.ndarray, index: int, pose_convention: str, metres_per_unit: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Baselines (metres) and rotation angles (degrees), both [V], of every frame to frame
    ``index``; poses [V, 4, 4] in ``pose_convention``, translations in pose units. NaN for a frame
    whose pose has a problem (:func:`pose_problems`), and everywhere where frame ``index``'s has."""
    poses = np.asarray(poses, dtype=np.float64)
    usable = usable_poses(poses)
    distance, angle = np.full(len(poses), np.nan), np.full(len(poses), np.nan)
    if not usable[index]:
        return distance, angle
    good = poses[usable]
    c2w = np.linalg.inv(good) if pose_convention == "world_to_camera" else good
    centres, rotations = c2w[:, :3, 3], c2w[:, :3, :3]
    own = int(np.count_nonzero(usable[:index]))  # frame ``index`` among the usable ones
    distance[usable] = np.linalg.norm(centres - centres[own], axis=1) * metres_per_unit
    relative = np.einsum("ij,vjk->vik", rotations[own].T, rotations)
    cosine = (np.trace(relative, axis1=1, axis2=2) - 1) / 2
    angle[usable] = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    return distance, angle


def choose_references(
    poses: np.ndarray,
    index: int,
    pose_convention: str,
    count: int = 2,
    metres_per_unit: float = 1.0,
    baseline_m: tuple[float, float] = REFERENCE_BASELINE_M,
    max_angle_deg: float = MAX_REFERENCE_ANGLE_DEG,
    target_baseline_m: float = TARGET_BASELINE_M,
) -> list[int]:
    """Indices of up to ``count`` frames whose baseline to frame ``index`` lies in ``baseline_m``
    (metres: pose units times ``metres_per_unit``) and whose rotation differs by at most
    ``max_angle_deg``, those nearest ``target_baseline_m`` first (the kind of spacing MVS2D's
    ScanNet triples have). The same neighbours at any unit, given its scale. A frame whose pose
    has a problem (:func:`pose_problems`) is never chosen, and has none."""
    distance, angle = neighbour_geometry(poses, index, pose_convention, metres_per_unit)
    ok = (distance >= baseline_m[0]) & (distance <= baseline_m[1]) & (angle <= max_angle_deg)
    ok[index] = False
    candidates = np.flatnonzero(ok)
    nearest_target = np.argsort(np.abs(distance[candidates] - target_baseline_m), kind="stable")
    return [int(i) for i in candidates[nearest_target][:count]]


def reference_windows() -> str:
    """What a frame must be to serve as a reference (:func:`choose_references`), in words."""
    low, high = REFERENCE_BASELINE_M
    return f"baseline {low:g}-{high:g} m and rotation <= {MAX_REFERENCE_ANGLE_DEG:g} deg"


def fewer_references_warning(chosen: dict[str, int], asked: int, listed: int = 5) -> str | None:
    """One line on the frames that got fewer references than ``asked`` (``chosen``: frame name
    -> how many :func:`choose_references` found; frames with none fail on their own and are
    not named here), the first ``listed`` of them by name; None where every frame got them all."""
    short = sorted(name for name, count in chosen.items() if 0 < count < asked)
    if not short:
        return None
    named = ", ".join(f"{name} ({chosen[name]})" for name in short[:listed])
    more = f" and {len(short) - listed} more" if len(short) > listed else ""
    return (
        f"{len(short)} of {len(chosen)} frames got fewer than the {asked} references asked: "
        f"{named}{more} (a reference needs {reference_windows()} to its frame)"
    )


def no_reference_reason(
    poses: np.ndarray, index: int, pose_convention: str, metres_per_unit: float
) -> str:
    """Why frame ``index`` has no reference: its pose's problem, or the windows and its nearest
    frame with a usable pose, in metres."""
    own_problem = pose_problems(np.asarray(poses)[index : index + 1])[0]
    if own_problem is not None:
        return f"unusable pose ({own_problem}): no references can be chosen for it"
    distance, angle = neighbour_geometry(poses, index, pose_convention, metres_per_unit)
    windows = reference_windows()
    others = np.delete(np.arange(len(poses)), index)
    others = others[np.isfinite(distance[others])]
    if not len(others):
        which = "frame with a usable pose" if len(poses) > 1 else "frame"
        return f"no other {which} (references need {windows})"
    nearest = others[np.argmin(distance[others])]
    return (
        f"no frame within {windows}: the nearest is {distance[nearest]:.4g} m away "
        f"(1 pose unit = {metres_per_unit:g} m) and turned {angle[nearest]:.1f} deg; "
        "if the poses are not in metres, give --unit-scale"
    )


def opencv_world_to_camera(pose: np.ndarray, pose_convention: str, axes: str) -> np.ndarray:
    """[4, 4] world-to-camera in OpenCV axes (x right, y down, z forward) and the pose's unit, of
    a pose in ``pose_convention`` and ``axes`` (``opencv`` or ``opengl``: y up, z backward)."""
    if pose_convention not in POSE_CONVENTIONS:
        raise ValueError(
            f"pose convention must be one of {POSE_CONVENTIONS}, got {pose_convention!r}"
        )
    w2c = np.linalg.inv(pose) if pose_convention == "camera_to_world" else np.array(pose, float)
    if axes == "opengl":
        w2c = np.diag([1.0, -1.0, -1.0, 1.0]) @ w2c
    elif axes not in AXES:
        raise ValueError(f"axes must be one of {AXES}, got {axes!r}")
    return w2c
