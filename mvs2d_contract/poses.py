"""Camera poses: conventions, validation and the relative transforms the network consumes.

A pose is a 4x4 rigid transform in metres. ``world_to_camera`` (extrinsics E, COLMAP) maps world
points into the camera frame; ``camera_to_world`` (ScanNet ``pose/*.txt``, TUM, SLAM) is its
inverse. Camera axes are OpenCV's (x right, y down, z forward); OpenGL axes (x right, y up, z
back: ARKit, Blender, NeRF) are converted by flipping y and z of the camera frame.
"""

from typing import Literal, get_args

import numpy as np

from mvs2d_contract.errors import GeometryError

PoseConvention = Literal["world_to_camera", "camera_to_world"]
Axes = Literal["opencv", "opengl"]
POSE_CONVENTIONS: tuple[str, ...] = get_args(PoseConvention)
AXES: tuple[str, ...] = get_args(Axes)

_FIELD = "poses"
_ORTHONORMAL_TOL = 1e-3
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def validate_poses(poses: np.ndarray, field: str = _FIELD) -> None:
    """Raise :class:`GeometryError` naming the view unless every pose is a finite rigid transform.

    Args:
        poses: [V, 4, 4]. Rotation orthonormal within 1e-3, determinant +1, last row (0, 0, 0, 1).
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise GeometryError(field, f"expected shape [V, 4, 4], got {list(p.shape)}")
    for view, pv in enumerate(p):
        if not np.all(np.isfinite(pv)):
            raise GeometryError(field, "holds NaN or Inf", view)
        if not np.allclose(pv[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
            raise GeometryError(field, f"last row must be (0, 0, 0, 1), got {pv[3].tolist()}", view)
        rot = pv[:3, :3]
        err = float(np.abs(rot.T @ rot - np.eye(3)).max())
        if err > _ORTHONORMAL_TOL:
            raise GeometryError(
                field, f"rotation is not orthonormal (max |R^T R - I| = {err:.3g})", view
            )
        det = float(np.linalg.det(rot))
        if det < 0:
            raise GeometryError(
                field, f"rotation has determinant {det:.3g} (a reflection, not +1)", view
            )


def invert_rigid(transforms: np.ndarray) -> np.ndarray:
    """Inverse of validated rigid transforms [..., 4, 4], in float64.

    The exact matrix inverse, not [R^T, -R^T t]: a rotation read from a file is orthonormal only
    to its printed precision, and at DTU's millimetre scale R^T would move points by ~0.01 mm.
    """
    return np.linalg.inv(np.asarray(transforms, dtype=np.float64))


def to_world_to_camera(
    poses: np.ndarray,
    convention: PoseConvention,
    axes: Axes = "opencv",
    unit_scale: float = 1.0,
) -> np.ndarray:
    """Validated world-to-camera extrinsics in OpenCV axes and metres.

    Args:
        poses: [V, 4, 4] as the caller gives them.
        convention: which transform the caller gives (no default: nothing guesses it).
        axes: the caller's camera axes.
        unit_scale: metres per caller unit (translations are multiplied by it).
    Returns:
        [V, 4, 4] float64 world-to-camera, OpenCV axes, metres.
    """
    if convention not in POSE_CONVENTIONS:
        raise GeometryError(
            "pose_convention", f"must be one of {list(POSE_CONVENTIONS)}, got {convention!r}"
        )
    if axes not in AXES:
        raise GeometryError("axes", f"must be one of {list(AXES)}, got {axes!r}")
    if not (np.isfinite(unit_scale) and unit_scale > 0):
        raise GeometryError("unit_scale", f"must be a finite number > 0, got {unit_scale!r}")
    p = np.array(poses, dtype=np.float64, copy=True)
    validate_poses(p)
    w2c = invert_rigid(p) if convention == "camera_to_world" else p
    if axes == "opengl":
        w2c = _OPENGL_TO_OPENCV @ w2c
    w2c[..., :3, 3] *= unit_scale
    return w2c


def ref_from_source(world_to_camera: np.ndarray) -> np.ndarray:
    """Relative transforms ``T_i = E_i @ inv(E_0)``: source-camera points to reference-camera ones.

    Args:
        world_to_camera: [V, 4, 4], the source first.
    Returns:
        [V - 1, 4, 4] float64.

    >>> e = np.stack([np.eye(4), np.eye(4)]); e[1, 0, 3] = 0.1
    >>> ref_from_source(e)[0, :3, 3].tolist()
    [0.1, 0.0, 0.0]
    """
    e = np.asarray(world_to_camera, dtype=np.float64)
    if e.ndim != 3 or e.shape[0] < 2 or e.shape[1:] != (4, 4):
        raise GeometryError(
            _FIELD, f"need [V >= 2, 4, 4] world-to-camera poses, got {list(e.shape)}"
        )
    return e[1:] @ invert_rigid(e[0])
