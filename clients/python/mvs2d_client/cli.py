"""``mvs2d-client``: depth for one frame, or a whole sequence (``scan``), from the shell."""

import argparse
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from mvs2d_client import data
from mvs2d_client.client import Client
from mvs2d_client.errors import MVS2DError
from mvs2d_client.metrics import NAMES, depth_metrics


def _load_matrices(path: Path, size: int) -> np.ndarray:
    """A text file of one or more size x size matrices (rows of numbers) -> [M, size, size]."""
    values = np.loadtxt(path, ndmin=2)
    if values.shape[1] != size or values.shape[0] % size:
        raise ValueError(
            f"{path}: expected rows of {size} numbers in blocks of {size}, got {values.shape}"
        )
    return values.reshape(-1, size, size)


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
    intrinsics = _load_matrices(args.intrinsics, 3)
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


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int) -> None:
        self.total, self.done, self.started = total, 0, time.monotonic()
        self.lock = threading.Lock()

    def step(self, label: str) -> None:
        with self.lock:
            self.done += 1
            width = 30
            filled = int(width * self.done / max(self.total, 1))
            rate = self.done / max(time.monotonic() - self.started, 1e-6)
            bar = "#" * filled + "-" * (width - filled)
            print(
                f"\r[{bar}] {self.done}/{self.total} {rate:.2f} frames/s {label:<20}",
                end="",
                file=sys.stderr,
            )
            if self.done == self.total:
                print(file=sys.stderr)


def scan_command(args: argparse.Namespace) -> int:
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
    progress = _Progress(len(todo))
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
            progress.step(frame.name)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mvs2d-client", description="Call an mvs2d depth service."
    )
    parser.add_argument("--server", default="http://127.0.0.1:8000")
    parser.add_argument("--timeout", type=float, default=300.0)
    parser.add_argument("--retries", type=int, default=3)
    commands = parser.add_subparsers(dest="command", required=True)

    one = commands.add_parser("depth", help="depth of one source image")
    one.add_argument("--source", type=Path, required=True)
    one.add_argument(
        "--reference", type=Path, action="append", required=True, help="repeat per reference"
    )
    one.add_argument(
        "--intrinsics", type=Path, required=True, help="3x3 (shared) or one 3x3 per view"
    )
    one.add_argument("--poses", type=Path, required=True, help="one 4x4 per view, source first")
    one.add_argument(
        "--pose-convention", required=True, choices=["world_to_camera", "camera_to_world"]
    )
    one.add_argument("--axes", default="opencv", choices=["opencv", "opengl"])
    one.add_argument("--unit-scale", type=float, default=1.0, help="metres per pose unit")
    one.add_argument("--out", type=Path, required=True, help=".png (16-bit mm) or .npy (float32)")
    one.set_defaults(run=depth_command)

    scan = commands.add_parser(
        "scan", help="every frame of a ScanNet-style folder or COLMAP text model"
    )
    scan.add_argument("folder")
    scan.add_argument("--out", required=True)
    scan.add_argument(
        "--pose-convention",
        choices=["world_to_camera", "camera_to_world"],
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

    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (MVS2DError, OSError, ValueError) as err:
        print(f"mvs2d-client: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
