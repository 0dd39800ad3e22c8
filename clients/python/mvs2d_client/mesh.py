"""A mesh from filtered depth maps: Open3D's scalable TSDF volume (the ``mesh`` extra), fed frame
by frame, then marching cubes. Sizes are in the poses' unit."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs2d_client.fusion import FilteredFrame
from mvs2d_client.ply import GREY

MESH_EXTRA = "pip install 'mvs2d-client[mesh]' (Open3D; on Debian/Ubuntu it needs libusb-1.0-0)"


@dataclass(frozen=True)
class MeshSettings:
    """TSDF sizes in metres (defaults measured in docs/fusion.md), converted to pose units by the
    caller's unit scale."""

    voxel_m: float = 0.02
    truncation_m: float = 0.08
    max_depth_m: float = 8.0

    def __post_init__(self) -> None:
        if not 0 < self.voxel_m < self.truncation_m:
            raise ValueError("mesh: need 0 < voxel size < truncation distance")
        if not self.max_depth_m > 0:
            raise ValueError(f"mesh: the maximum depth must be > 0, got {self.max_depth_m}")


def _open3d():
    try:
        import open3d
    except ImportError as err:
        raise ImportError(f"--mesh needs Open3D: {MESH_EXTRA} ({err})") from None
    return open3d


class TsdfMesh:
    """Integrates :class:`FilteredFrame` s (call it with each) and writes the mesh."""

    def __init__(self, settings: MeshSettings, metres_per_unit: float) -> None:
        o3d = _open3d()
        self.o3d, self.unit = o3d, metres_per_unit
        self.max_depth = settings.max_depth_m / metres_per_unit
        self.volume = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=settings.voxel_m / metres_per_unit,
            sdf_trunc=settings.truncation_m / metres_per_unit,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        )

    def __call__(self, filtered: FilteredFrame) -> None:
        o3d, frame = self.o3d, filtered.frame
        height, width = filtered.depth.shape
        colour = (
            filtered.colour
            if filtered.colour is not None
            else np.broadcast_to(GREY, (height, width, 3))
        )
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(colour, np.uint8)),
            o3d.geometry.Image(np.ascontiguousarray(filtered.depth, np.float32)),
            depth_scale=1.0,
            depth_trunc=self.max_depth,
            convert_rgb_to_intensity=False,
        )
        k = frame.intrinsics
        if abs(k[0, 1]) > 1e-9:
            raise ValueError(f"{frame.name}: Open3D's TSDF takes no skew (K[0, 1] = {k[0, 1]})")
        intrinsic = o3d.camera.PinholeCameraIntrinsic(
            width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        )
        self.volume.integrate(rgbd, intrinsic, np.asarray(frame.world_to_camera, np.float64))

    def write(self, path: str | Path) -> tuple[int, int]:
        """Writes the mesh as binary PLY (vertex colours and normals); returns (vertices,
        triangles)."""
        mesh = self.volume.extract_triangle_mesh()
        if not len(mesh.vertices):
            raise ValueError("mesh: the TSDF holds no surface (did fusion keep any point?)")
        mesh.compute_vertex_normals()
        partial = Path(path).with_name(Path(path).name + ".partial.ply")
        if not self.o3d.io.write_triangle_mesh(str(partial), mesh, write_ascii=False):
            raise OSError(f"Open3D could not write {path}")
        partial.replace(path)
        return len(mesh.vertices), len(mesh.triangles)
