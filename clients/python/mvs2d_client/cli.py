"""``mvs2d-client``: depth for one frame, or a whole sequence (``scan``), from the shell."""

import argparse
import importlib.util
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mvs2d_client import data
from mvs2d_client.client import Client
from mvs2d_client.errors import MVS2DError
from mvs2d_client.metrics import NAMES, depth_metrics

POSE_CONVENTIONS = ("world_to_camera", "camera_to_world")
AXES = ("opencv", "opengl")
LOCAL_SERVER = "http://127.0.0.1:8000"
DEFAULT_SERVER = os.environ.get("MVS2D_SERVER", LOCAL_SERVER)
"""Where the service is unless --server says: ``$MVS2D_SERVER``, else the local default."""


def _load_matrices(paths: list[Path], size: int) -> np.ndarray:
    """Text files of one or more size x size matrices (rows of numbers), in order ->
    [M, size, size]."""
    blocks = []
    for path in paths:
        values = np.loadtxt(path, ndmin=2)
        if values.shape[1] != size or values.shape[0] % size:
            raise ValueError(
                f"{path}: expected rows of {size} numbers in blocks of {size}, got {values.shape}"
            )
        blocks.append(values.reshape(-1, size, size))
    return np.concatenate(blocks)


def _write_outputs(
    out: Path, stem: str, result, intrinsics: np.ndarray, image: Path | None, min_confidence: float
):
    data.write_npy(out / f"{stem}_confidence.npy", result.confidence)
    data.write_preview_png(out / f"{stem}_preview.png", result.depth)
    colours = None
    if image is not None:
        try:
            colours = data.read_rgb(image)
        except ImportError:
            colours = None  # the PLY gets a neutral colour without Pillow
    data.write_ply(
        out / f"{stem}.ply", result.depth, intrinsics, colours, result.confidence, min_confidence
    )
    data.write_npy(out / f"{stem}_depth.npy", result.depth)
    data.write_depth_png(
        out / f"{stem}_depth.png", result.depth
    )  # written last: marks the frame done


def depth_command(args: argparse.Namespace) -> int:
    intrinsics = _load_matrices([args.intrinsics], 3)
    poses = _load_matrices(args.poses, 4)
    with Client(args.server, timeout=args.timeout, retries=args.retries) as client:
        result = client.depth(
            args.source,
            args.reference,
            intrinsics if len(intrinsics) > 1 else intrinsics[0],
            poses,
            args.pose_convention,
            args.axes,
            args.unit_scale,
        )
    if args.out.suffix == ".npy":
        data.write_npy(args.out, result.depth)
    else:
        invalid = data.write_depth_png(args.out, result.depth * args.unit_scale)
        if invalid:
            print(f"{invalid} pixels had no valid depth (0 in the PNG)", file=sys.stderr)
    print(
        f"wrote {args.out} ({result.depth.shape[1]}x{result.depth.shape[0]}, model {result.model_id})"
    )
    return 0


def scan_command(args: argparse.Namespace) -> int:
    if args.eval and importlib.util.find_spec("PIL") is None:
        print(
            "mvs2d-client scan: --eval reads depth PNGs with Pillow: "
            "pip install 'mvs2d-client[images]'",
            file=sys.stderr,
        )
        return 2
    folder = Path(args.folder)
    if (folder / "cameras.txt").is_file():
        frames = data.read_colmap_text(folder, args.images or folder / "images")
        convention = "world_to_camera"
    else:
        frames = data.read_scannet_folder(folder)
        convention = args.pose_convention
        if convention is None:
            print(
                "mvs2d-client scan: give --pose-convention for a ScanNet-style folder",
                file=sys.stderr,
            )
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    poses = np.stack([f.pose for f in frames])
    todo, skipped, failed, metrics = [], 0, [], []
    for index, frame in enumerate(frames):
        if (out / f"{frame.name}_depth.png").is_file():
            skipped += 1
        else:
            todo.append(index)
    progress = tqdm(total=len(todo), unit="frame", file=sys.stderr, disable=not todo)
    started = time.monotonic()

    def run(index: int):
        frame = frames[index]
        chosen = data.choose_references(poses, index, convention, count=args.references)
        if not chosen:
            raise MVS2DError(f"{frame.name}: no frame within the baseline and angle windows")
        views = [index, *chosen]
        result = client.depth(
            frame.image,
            [frames[i].image for i in chosen],
            np.stack([frames[i].intrinsics for i in views]),
            poses[views],
            convention,
        )
        _write_outputs(out, frame.name, result, frame.intrinsics, frame.image, args.min_confidence)
        return frame, result

    with (
        Client(args.server, timeout=args.timeout, retries=args.retries) as client,
        ThreadPoolExecutor(args.concurrency) as pool,
    ):
        futures = {pool.submit(run, i): i for i in todo}
        for future in as_completed(futures):
            frame = frames[futures[future]]
            try:
                _, result = future.result()
                if args.eval and frame.depth is not None:
                    metrics.append(
                        depth_metrics(
                            result.depth,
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
    )
    for line in failed:
        print(f"  failed {line}")
    if args.eval:
        if metrics:
            print(f"depth metrics over {len(metrics)} frames (mean per frame):")
            for name in NAMES:
                print(f"  {name:>13} {np.nanmean([m[name] for m in metrics]):.4f}")
        else:
            print("--eval: no new frame with ground-truth depth")
    return 1 if failed else 0


def _connection_options(with_defaults: bool) -> argparse.ArgumentParser:
    """--server, --timeout and --retries, for the main parser (with defaults) and for each
    subcommand (without, so that they may come before or after the subcommand)."""
    options = argparse.ArgumentParser(add_help=False)

    def default(value: object) -> object:
        return value if with_defaults else argparse.SUPPRESS

    options.add_argument(
        "--server",
        default=default(DEFAULT_SERVER),
        help=f"service URL (default: $MVS2D_SERVER, else {LOCAL_SERVER})",
    )
    options.add_argument(
        "--timeout", type=float, default=default(300.0), help="seconds per request (default 300)"
    )
    options.add_argument(
        "--retries", type=int, default=default(3), help="retries of 503s and connection errors"
    )
    return options


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mvs2d-client",
        description="Call an mvs2d depth service.",
        parents=[_connection_options(with_defaults=True)],
    )
    commands = parser.add_subparsers(dest="command", required=True)
    connection = _connection_options(with_defaults=False)

    one = commands.add_parser("depth", help="depth of one source image", parents=[connection])
    one.add_argument("--source", type=Path, required=True)
    one.add_argument(
        "--reference", type=Path, action="append", required=True, help="repeat per reference"
    )
    one.add_argument(
        "--intrinsics", type=Path, required=True, help="3x3 (shared) or one 3x3 per view"
    )
    one.add_argument(
        "--poses",
        type=Path,
        nargs="+",
        required=True,
        help="files of 4x4 poses, read in order: one per view, source first",
    )
    one.add_argument("--pose-convention", required=True, choices=POSE_CONVENTIONS)
    one.add_argument("--axes", default="opencv", choices=AXES)
    one.add_argument("--unit-scale", type=float, default=1.0, help="metres per pose unit")
    one.add_argument("--out", type=Path, required=True, help=".png (16-bit mm) or .npy (float32)")
    one.set_defaults(run=depth_command)

    scan = commands.add_parser(
        "scan",
        help="every frame of a ScanNet-style folder or COLMAP text model",
        parents=[connection],
    )
    scan.add_argument("folder")
    scan.add_argument("--out", required=True)
    scan.add_argument(
        "--pose-convention",
        choices=POSE_CONVENTIONS,
        help="of the ScanNet-style pose files (COLMAP is world_to_camera)",
    )
    scan.add_argument(
        "--images", type=Path, help="image folder of a COLMAP model (default FOLDER/images)"
    )
    scan.add_argument("--references", type=int, default=2, help="references per frame")
    scan.add_argument("--concurrency", type=int, default=2)
    scan.add_argument(
        "--min-confidence", type=float, default=0.0, help="PLY points below are left out"
    )
    scan.add_argument(
        "--eval", action="store_true", help="metrics against depth/*.png where present"
    )
    scan.add_argument("--min-depth", type=float, default=0.3)
    scan.add_argument("--max-depth", type=float, default=10.0)
    scan.set_defaults(run=scan_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (MVS2DError, OSError, ValueError) as err:
        print(f"mvs2d-client: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
