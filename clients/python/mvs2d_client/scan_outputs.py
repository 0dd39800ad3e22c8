"""The files ``mvs2d-client scan`` writes per frame, and reading them back for fusion.

Per frame ``<name>``: ``_confidence.npy``, ``_preview.png``, ``.ply`` (camera frame),
``_depth.npy`` (float32, the poses' unit), with refined rotations ``_refinement.json`` (each
reference's correction in degrees and the depth's factor), and, last, ``_depth.png`` (16-bit
millimetres of metric depth), whose presence marks the frame done. ``scan.json``: the settings the first run that
wrote frames there made them with.
"""

import json
from pathlib import Path
from typing import Protocol

import numpy as np

from mvs2d_client import data
from mvs2d_client.fusion import FrameMaps, FusionFrame
from mvs2d_client.scene import Frame, Scene, opencv_world_to_camera


class DepthMapsLike(Protocol):
    """What a frame's files are made of: [H, W] float32 ``depth`` (pose units) and
    ``confidence``, and where rotations were refined what that did (the SDK's DepthResult, or
    the engine's DepthMaps in ``mvs2d-batch``)."""

    depth: np.ndarray
    confidence: np.ndarray
    rotation_corrections_deg: list[float] | None
    depth_scale_correction: float | None


SETTINGS_FILE = "scan.json"
DONE_SUFFIX = "_depth.png"
REFINEMENT_SUFFIX = "_refinement.json"


def frame_settings(
    scene: Scene,
    working_resolution: tuple[int, int] | None,
    references: int,
    refine_rotations: bool,
    axes: str,
    min_confidence: float,
) -> dict[str, object]:
    """What shapes a frame's files, as JSON values (``scan.json``): the request's options, the
    poses' reading and the PLY's confidence cut."""
    return {
        "working_resolution": "the model's"
        if working_resolution is None
        else list(working_resolution),
        "references": references,
        "refine_rotations": refine_rotations,
        "pose_convention": scene.pose_convention,
        "axes": axes,
        "metres_per_unit": scene.metres_per_unit(),
        "min_confidence": min_confidence,
    }


def settings_changes(out: Path, settings: dict[str, object]) -> list[str]:
    """``"key: A before, B now"`` for each setting that differs from those ``out``'s frames were
    made with. Where no frame is done in ``out`` yet, none, and ``settings`` become the record;
    where frames are done but no record is there (made before records), none either: they
    cannot be checked.

    Args:
        settings: what shapes a frame's files (:func:`frame_settings`).
    """
    path = out / SETTINGS_FILE
    if not any(out.glob(f"*{DONE_SUFFIX}")):
        data.atomic_write(path, json.dumps(settings, indent=1).encode())
        return []
    if not path.is_file():
        return []
    before = json.loads(path.read_text())
    return [
        f"{key}: {before.get(key)!r} before, {value!r} now"
        for key, value in settings.items()
        if before.get(key) != value
    ]


def settings_warning(out: Path, done: int, changes: list[str]) -> str:
    """The warning that ``done`` frames in ``out`` were made with other settings
    (:func:`settings_changes`), and what happens to them."""
    return (
        f"the {done} frames already done in {out} were made with other settings "
        f"({'; '.join(changes)}); they are kept as they are, and frames written now use this "
        "run's (another --out makes them all anew)"
    )


def is_done(out: Path, name: str) -> bool:
    """Whether frame ``name``'s outputs are complete in ``out``."""
    return (out / f"{name}{DONE_SUFFIX}").is_file()


def write_frame(
    out: Path,
    frame: Frame,
    result: DepthMapsLike,
    min_confidence: float,
    metres_per_unit: float,
) -> None:
    """A frame's files, the depth PNG last (it marks the frame done)."""
    stem = frame.name
    data.write_npy(out / f"{stem}_confidence.npy", result.confidence)
    data.write_preview_png(out / f"{stem}_preview.png", result.depth)
    colours = _colour_or_none(frame.image)
    data.write_ply(
        out / f"{stem}.ply",
        result.depth,
        frame.intrinsics,
        colours,
        result.confidence,
        min_confidence,
    )
    data.write_npy(out / f"{stem}_depth.npy", result.depth)
    if result.rotation_corrections_deg is not None:
        refinement = {
            "rotation_corrections_deg": result.rotation_corrections_deg,
            "depth_scale_correction": result.depth_scale_correction,
        }
        data.atomic_write(out / f"{stem}{REFINEMENT_SUFFIX}", json.dumps(refinement).encode())
    data.write_depth_png(out / f"{stem}{DONE_SUFFIX}", result.depth * metres_per_unit)


def fusion_frames(scene: Scene, out: Path, axes: str) -> tuple[list[FusionFrame], list[str]]:
    """The done frames of ``scene`` in ``out`` as fusion inputs (maps read when fusion asks),
    and the names of the frames that are not done."""
    frames, missing = [], []
    for frame in scene.frames:
        if not is_done(out, frame.name):
            missing.append(frame.name)
            continue
        world_to_camera = opencv_world_to_camera(frame.pose, scene.pose_convention, axes)
        frames.append(
            FusionFrame(frame.name, frame.intrinsics, world_to_camera, _reader(out, frame))
        )
    return frames, missing


def colours_available() -> bool:
    """Whether images can be read for colour (Pillow); without, points are grey."""
    import importlib.util

    return importlib.util.find_spec("PIL") is not None


def _reader(out: Path, frame: Frame):
    def read() -> FrameMaps:
        depth = np.load(out / f"{frame.name}_depth.npy")
        confidence = np.load(out / f"{frame.name}_confidence.npy")
        return FrameMaps(depth, confidence, _colour_or_none(frame.image))

    return read


def _colour_or_none(image: Path) -> np.ndarray | None:
    return data.read_rgb(image) if colours_available() else None
