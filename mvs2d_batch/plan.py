"""What a batch job does: one row per frame still to do, with its references chosen by the
scan's rule, for the folders given."""

import json
from dataclasses import dataclass
from pathlib import Path

from mvs2d_client import scan_outputs
from mvs2d_client.scene import choose_references, no_reference_reason
from mvs2d_client.sequence import read_sequence


@dataclass
class Plan:
    """``rows`` for Ray (plain values; a frame's views, cameras and poses as one JSON string),
    frames ``skipped`` as done, ``failed`` (name: why)."""

    rows: list[dict]
    skipped: int
    failed: list[str]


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
) -> Plan:
    """The frames of ``folders`` not yet done in their output folders."""
    rows, skipped, failed = [], 0, []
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
        for index, frame in enumerate(scene.frames):
            if scan_outputs.is_done(target, frame.name):
                skipped += 1
                continue
            chosen = choose_references(poses, index, scene.pose_convention, references, unit)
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
    return Plan(rows, skipped, failed)
