"""A sequence folder as a :class:`~mvs2d_client.scene.Scene`, as ``mvs2d-client scan`` and
``mvs2d-batch`` read it: a COLMAP text model where the folder has ``cameras.txt``, else a
ScanNet-style folder; options that do not apply to it are refused, not ignored."""

from pathlib import Path

from mvs2d_client.colmap import read_colmap_text
from mvs2d_client.scene import Scene, read_scannet_folder
from mvs2d_client.usage import UsageError


def read_sequence(
    folder: str | Path,
    pose_convention: str | None,
    unit_scale: float | str | None,
    images: Path | None = None,
    depths: Path | None = None,
) -> Scene:
    """The frames of ``folder`` (``unit_scale``: metres per pose unit, ``"auto"`` or None;
    ``images``: a COLMAP model's image folder, default FOLDER/images; ``depths``: ground truth,
    default FOLDER/depth). Raises :class:`UsageError` for options that do not fit the folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such folder")
    if not (folder / "cameras.txt").is_file() and not (folder / "intrinsics.txt").is_file():
        raise UsageError(
            f"{folder}: neither a COLMAP text model (cameras.txt, images.txt, points3D.txt) nor "
            "a ScanNet-style folder (intrinsics.txt, rgb/, pose/)"
        )
    if depths is not None and not depths.is_dir():
        raise UsageError(f"--depths {depths}: no such folder")
    depths = depths or folder / "depth"
    if (folder / "cameras.txt").is_file():
        if pose_convention not in (None, "world_to_camera"):
            raise UsageError(
                f"COLMAP poses are world_to_camera: --pose-convention {pose_convention} "
                "does not apply to a COLMAP model"
            )
        if unit_scale is None:
            raise UsageError(
                "COLMAP models are up to scale: give --unit-scale METRES_PER_UNIT, or "
                "--unit-scale auto to estimate it from points3D.txt"
            )
        return read_colmap_text(folder, images or folder / "images", unit_scale, depths)
    if images is not None:
        raise UsageError(f"--images applies to COLMAP models only ({folder} has no cameras.txt)")
    if pose_convention is None:
        raise UsageError("give --pose-convention for a ScanNet-style folder")
    if unit_scale == "auto":
        raise UsageError(
            "--unit-scale auto needs a COLMAP model's sparse points (points3D.txt); "
            "a ScanNet-style folder takes metres per pose unit (default 1)"
        )
    return read_scannet_folder(
        folder, pose_convention, 1.0 if unit_scale is None else unit_scale, depths
    )
