"""``mvs2d-client scan``: every frame of a sequence through the service, then (``--fuse``,
``--mesh``) one point cloud and a mesh."""

import argparse
import importlib.util
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mvs2d_client import data, scan_outputs
from mvs2d_client.client import Client
from mvs2d_client.errors import MVS2DError
from mvs2d_client.fusion import FilteredFrame, FusionSettings, fuse
from mvs2d_client.mesh import MeshSettings, TsdfMesh
from mvs2d_client.metrics import NAMES, depth_metrics
from mvs2d_client.scene import (
    Scene,
    choose_references,
    fewer_references_warning,
    no_reference_reason,
)
from mvs2d_client.sequence import read_sequence
from mvs2d_client.usage import UsageError, units_line


def scan_command(args: argparse.Namespace) -> int:
    if args.eval and importlib.util.find_spec("PIL") is None:
        raise UsageError("--eval reads depth PNGs with Pillow: pip install 'mvs2d-client[images]'")
    scene = read_sequence(
        args.folder, args.pose_convention, args.unit_scale, args.images, args.depths
    )
    frames, convention = scene.frames, scene.pose_convention
    metres_per_unit = scene.metres_per_unit()
    if args.eval and not any(frame.depth is not None for frame in frames):
        raise UsageError(
            f"--eval: no ground-truth depth maps <frame>.png in {args.depths or Path(args.folder) / 'depth'}"
        )
    if args.eval and args.min_depth >= args.max_depth:
        raise UsageError(
            f"--min-depth {args.min_depth:g} must be under --max-depth {args.max_depth:g}"
        )
    # checked before any frame is sent: the fusion settings, the mesh's (and Open3D)
    fusion = _fusion_settings(args)
    mesh = _mesh_or_none(args, scene)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} is a file; give a folder (made if missing)")
    out.mkdir(parents=True, exist_ok=True)
    poses = scene.poses
    todo, skipped, failed, metrics, resolutions = [], 0, [], [], set()
    for index, frame in enumerate(frames):
        if scan_outputs.is_done(out, frame.name):
            skipped += 1
        else:
            todo.append(index)
    settings = scan_outputs.frame_settings(
        scene,
        args.working_resolution,
        args.references,
        args.refine_rotations,
        args.axes,
        args.min_confidence,
    )
    changes = scan_outputs.settings_changes(out, settings)
    if changes and skipped:
        print(f"warning: {scan_outputs.settings_warning(out, skipped, changes)}", file=sys.stderr)
    chosen_for = {
        index: choose_references(
            poses, index, convention, count=args.references, metres_per_unit=metres_per_unit
        )
        for index in todo
    }
    short = fewer_references_warning(
        {frames[index].name: len(chosen) for index, chosen in chosen_for.items()}, args.references
    )
    if short:
        print(f"warning: {short}", file=sys.stderr)
    progress = tqdm(total=len(todo), unit="frame", file=sys.stderr, disable=not todo)
    started = time.monotonic()

    def run(index: int):
        frame, chosen = frames[index], chosen_for[index]
        if not chosen:
            reason = no_reference_reason(poses, index, convention, metres_per_unit)
            raise MVS2DError(reason)
        views = [index, *chosen]
        result = client.depth(
            frame.image,
            [frames[i].image for i in chosen],
            np.stack([frames[i].intrinsics for i in views]),
            poses[views],
            convention,
            args.axes,
            metres_per_unit,
            args.working_resolution,
            args.refine_rotations,
        )
        scan_outputs.write_frame(out, frame, result, args.min_confidence, metres_per_unit)
        return [frames[i].name for i in chosen], result

    with (
        Client(args.server, timeout=args.timeout, retries=args.retries) as client,
        ThreadPoolExecutor(args.concurrency) as pool,
    ):
        futures = {pool.submit(run, i): i for i in todo}
        for future in as_completed(futures):
            frame = frames[futures[future]]
            try:
                references, result = future.result()
                resolutions.add(result.working_resolution)
                for warning in result.warnings:
                    progress.write(
                        f"warning: {frame.name} (references {', '.join(references)}): {warning}",
                        file=sys.stderr,
                    )
                if args.eval and frame.depth is not None:
                    metrics.append(
                        depth_metrics(
                            result.depth * metres_per_unit,
                            data.read_depth_png_mm(frame.depth),
                            args.min_depth,
                            args.max_depth,
                        )
                    )
            except (MVS2DError, OSError, ValueError) as err:
                failed.append(f"{frame.name}: {err}")
            progress.set_postfix_str(frame.name)
            progress.update(1)
    progress.close()
    elapsed = time.monotonic() - started
    print(
        f"{len(todo) - len(failed)} frames written, {skipped} already done, {len(failed)} failed in {elapsed:.1f} s"
        + _resolutions_text(resolutions)
    )
    print(units_line(scene.unit_scale))
    for line in failed:
        print(f"  failed {line}")
    if args.eval:
        if metrics:
            print(f"depth metrics over {len(metrics)} frames (mean per frame, metres):")
            for name in NAMES:
                print(f"  {name:>13} {np.nanmean([m[name] for m in metrics]):.4f}")
        else:
            print("--eval: no new frame with ground-truth depth")
    if args.fuse or args.mesh:
        _fuse_scan(args, scene, out, fusion, mesh)
    return 1 if failed else 0


def _resolutions_text(resolutions: set[tuple[int, int]]) -> str:
    """The summary's note of the working resolutions (H, W) the frames ran at."""
    if not resolutions:
        return ""
    listed = ", ".join(f"{w} wide x {h} high" for h, w in sorted(resolutions))
    return f", working resolution {listed}"


def _mesh_or_none(args: argparse.Namespace, scene: Scene) -> TsdfMesh | None:
    """The TSDF volume ``--mesh`` integrates into; a :class:`UsageError` without Open3D."""
    if not args.mesh:
        return None
    try:
        settings = MeshSettings(args.mesh_voxel, args.mesh_truncation, args.mesh_max_depth)
    except ValueError as err:
        raise UsageError(
            f"{err} (--mesh-voxel {args.mesh_voxel:g}, --mesh-truncation {args.mesh_truncation:g})"
        ) from None
    try:
        return TsdfMesh(settings, scene.metres_per_unit())
    except ImportError as err:
        raise UsageError(str(err)) from None


def _fusion_settings(args: argparse.Namespace) -> FusionSettings:
    """The --fuse-* options; a :class:`UsageError` where they do not fit together."""
    if (args.fuse or args.mesh) and args.fuse_refine and not scan_outputs.colours_available():
        raise UsageError(
            "--fuse refines the depth against the images, which needs Pillow: pip install "
            "'mvs2d-client[images]', or give --no-fuse-refine"
        )
    try:
        return FusionSettings(
            neighbours=args.fuse_neighbours,
            min_agreeing=args.fuse_agree,
            max_relative_depth=args.fuse_depth_error,
            max_pixel_error=args.fuse_pixel_error,
            min_confidence=args.fuse_min_confidence,
            window=max(FusionSettings.window, args.fuse_neighbours + 1),
            refine=args.fuse_refine,
        )
    except ValueError as err:  # min_agreeing > neighbours: the other fields are checked by type
        raise UsageError(f"{err}: --fuse-agree is over --fuse-neighbours") from None


def _fuse_scan(
    args: argparse.Namespace,
    scene: Scene,
    out: Path,
    settings: FusionSettings,
    mesh: TsdfMesh | None,
) -> None:
    """``--fuse`` / ``--mesh``: OUT/fused.ply (and, with ``mesh``, OUT/mesh.ply) from the depth
    files in OUT."""
    frames, missing = scan_outputs.fusion_frames(scene, out, args.axes)
    if not frames:
        raise MVS2DError(f"--fuse: no frame of {args.folder} is done in {out}")
    started = time.monotonic()
    what = "fuse" if mesh is None else "fuse + mesh"
    with tqdm(total=len(frames), unit="frame", desc=what, file=sys.stderr) as progress:

        def each(filtered: FilteredFrame) -> None:
            if mesh is not None:
                mesh(filtered)
            progress.update(1)

        report = fuse(frames, out / "fused.ply", settings, consumer=each)
    colour = "colour" if scan_outputs.colours_available() else "grey (no Pillow)"
    print(
        f"fused {report.points} points from {len(frames)} frames into {out / 'fused.ply'} "
        f"(world frame of the poses, their unit; {colour}, normals; "
        + ("depth refined photometrically; " if settings.refine else "")
        + f">= {settings.min_agreeing} of "
        f"{settings.neighbours} neighbours within {settings.max_relative_depth:g} relative depth "
        f"and {settings.max_pixel_error:g} px) in {time.monotonic() - started:.1f} s"
        + (f"; {len(missing)} frames not done: {', '.join(missing)}" if missing else "")
    )
    if mesh is not None:
        vertices, triangles = mesh.write(out / "mesh.ply")
        print(
            f"mesh: {vertices} vertices, {triangles} triangles into {out / 'mesh.ply'} "
            f"(TSDF, voxel {args.mesh_voxel:g} m)"
        )
