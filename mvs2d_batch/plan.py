"""What a batch job does: one row per frame still to do, with its references chosen by the
scan's rule, for the folders given."""

import json
from dataclasses import dataclass
from pathlib import Path

from mvs2d_client import scan_outputs
from mvs2d_client.scene import choose_references, fewer_references_warning, no_reference_reason
from mvs2d_client.sequence import read_sequence


@dataclass
class Plan:
    """``rows`` for Ray (plain values; a frame's views, cameras and poses as one JSON string),
    frames ``skipped`` as done, ``failed`` (name: why), and ``warnings``: output folders whose
    frames done were made with other settings (their ``scan.json``)."""

    rows: list[dict]
    skipped: int
    failed: list[str]
    warnings: list[str]


def output_folder(out: Path, folder: Path, several: bool) -> Path:
    """OUT for one folder; OUT/<folder name> for several."""
    return out / folder.name if several else out


def plan(
    folders: list[Path],
    out: Path,
    pose_convention: str | None,
    unit_scale: float | str | None,
    images: Path | None,
    references: int,
    axes: str = "opencv",
    working_resolution: tuple[int, int] | None = None,
    refine_rotations: bool = False,
    min_confidence: float = 0.0,
) -> Plan:
    """The frames of ``folders`` not yet done in their output folders; each output folder's
    ``scan.json`` records the settings (as ``mvs2d-client scan`` does), or is checked against
    them where frames are done there."""
    rows, skipped, failed, warnings = [], 0, [], []
    names = [folder.name for folder in folders]
    if len(set(names)) != len(names):
        raise ValueError(
            f"folders must have distinct names (their outputs go to OUT/<name>): {names}"
        )
    for folder in folders:
        scene = read_sequence(folder, pose_convention, unit_scale, images)
        target = output_folder(out, folder, len(folders) > 1)
        target.mkdir(parents=True, exist_ok=True)
        poses, unit = scene.poses, scene.metres_per_unit()
        settings = scan_outputs.frame_settings(
            scene, working_resolution, references, refine_rotations, axes, min_confidence
        )
        changes = scan_outputs.settings_changes(target, settings)
        done, chosen_counts = 0, {}
        for index, frame in enumerate(scene.frames):
            if scan_outputs.is_done(target, frame.name):
                done += 1
                continue
            chosen = choose_references(poses, index, scene.pose_convention, references, unit)
            chosen_counts[frame.name] = len(chosen)
            if not chosen:
                reason = no_reference_reason(poses, index, scene.pose_convention, unit)
                failed.append(f"{folder.name}/{frame.name}: {reason}")
                continue
            views = [index, *chosen]
            rows.append(
                {
                    "out": str(target),
                    "name": frame.name,
                    "views": json.dumps(  # one string: Ray keeps it as it is
                        {
                            "images": [str(scene.frames[i].image) for i in views],
                            "intrinsics": [scene.frames[i].intrinsics.tolist() for i in views],
                            "poses": poses[views].tolist(),
                        }
                    ),
                    "pose_convention": scene.pose_convention,
                    "axes": axes,
                    "unit_scale": unit,
                }
            )
        skipped += done
        if changes and done:
            warnings.append(scan_outputs.settings_warning(target, done, changes))
        short = fewer_references_warning(chosen_counts, references)
        if short:
            warnings.append(f"{folder.name}: {short}")
    return Plan(rows, skipped, failed, warnings)
