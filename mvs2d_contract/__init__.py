"""The contract between training and serving (no torch: numpy, OpenCV, onnx): geometry and the ONNX model format.

Conventions (see docs/geometry.md):
- pixels: u right, v down, origin at the centre of the top-left pixel;
- camera axes: OpenCV (x right, y down, z forward); OpenGL axes are converted at the edge;
- a pose is a 4x4 rigid transform, either ``world_to_camera`` or ``camera_to_world``;
- the network consumes ``ref_from_source[i] = E_i @ inv(E_0)`` (E = world_to_camera), float64.
"""

from mvs2d_contract.errors import ContractError, GeometryError, InputError
from mvs2d_contract.intrinsics import (
    as_per_view_intrinsics,
    principal_point_warnings,
    scale_intrinsics,
    validate_intrinsics,
)
from mvs2d_contract.poses import (
    AXES,
    POSE_CONVENTIONS,
    invert_rigid,
    ref_from_source,
    to_world_to_camera,
    validate_poses,
)

__all__ = [
    "AXES",
    "POSE_CONVENTIONS",
    "ContractError",
    "GeometryError",
    "InputError",
    "as_per_view_intrinsics",
    "principal_point_warnings",
    "invert_rigid",
    "ref_from_source",
    "scale_intrinsics",
    "to_world_to_camera",
    "validate_intrinsics",
    "validate_poses",
]
