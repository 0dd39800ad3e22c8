"""``mvs2d-client``: depth for one frame, or a whole sequence (``scan``), from the shell."""

import argparse
import importlib.util
import os
import sys
from pathlib import Path

import numpy as np

from mvs2d_client import data
from mvs2d_client.client import Client
from mvs2d_client.colmap import depths_in_view
from mvs2d_client.errors import MVS2DError
from mvs2d_client.fusion import FusionSettings
from mvs2d_client.mesh import MeshSettings
from mvs2d_client.option_types import positive_number, share, whole_number
from mvs2d_client.scale import UnitScale, auto_unit_scale, given_unit_scale, parse_unit_scale
from mvs2d_client.scan_command import scan_command
from mvs2d_client.scene import AXES, POSE_CONVENTIONS, opencv_world_to_camera
from mvs2d_client.usage import UsageError, units_line

UNIT_SCALE_HELP = (
    "metres per pose unit, or 'auto': estimated from COLMAP's sparse points, assuming an indoor "
    "scene (see 'From COLMAP' in the README)"
)
LOCAL_SERVER = "http://127.0.0.1:8000"
DEFAULT_SERVER = os.environ.get("MVS2D_SERVER", LOCAL_SERVER)
"""Where the service is unless --server says: ``$MVS2D_SERVER``, else the local default."""


def _load_poses(paths: list[Path]) -> np.ndarray:
    """Text files of one or more 4x4 poses (rows of numbers), in order -> [M, 4, 4]."""
    blocks = []
    for path in paths:
        values = data.read_numbers(path)
        if values.shape[1] != 4 or values.shape[0] % 4:
            raise ValueError(
                f"{path}: expected rows of 4 numbers in blocks of 4, got {values.shape}"
            )
        blocks.append(values.reshape(-1, 4, 4))
    return np.concatenate(blocks)


def _depth_unit_scale(
    args: argparse.Namespace, intrinsics: np.ndarray, poses: np.ndarray
) -> UnitScale:
    """``depth``'s --unit-scale: a number (default 1), or ``auto`` from --points3d."""
    if args.unit_scale != "auto":
        if args.points3d is not None:
            raise UsageError("--points3d is read only with --unit-scale auto")
        value = 1.0 if args.unit_scale is None else args.unit_scale
        return given_unit_scale(value, "metric poses" if value == 1 else "given")
    if args.points3d is None:
        raise UsageError("--unit-scale auto needs --points3d (the COLMAP model's points3D.txt)")
    if importlib.util.find_spec("PIL") is None:
        raise UsageError(
            "--unit-scale auto reads the source image's size with Pillow: "
            "pip install 'mvs2d-client[images]'"
        )
    world_to_camera = opencv_world_to_camera(poses[0], args.pose_convention, args.axes)
    depths = depths_in_view(
        args.points3d, world_to_camera, intrinsics[0], data.image_size(args.source)
    )
    return auto_unit_scale(depths, f"{args.points3d} (points seen by the source)")


def depth_command(args: argparse.Namespace) -> int:
    if not args.out.parent.is_dir():
        raise UsageError(f"--out: the folder {args.out.parent} does not exist")
    intrinsics = data.read_intrinsics(args.intrinsics)
    poses = _load_poses(args.poses)
    unit_scale = _depth_unit_scale(args, intrinsics, poses)
    with Client(args.server, timeout=args.timeout, retries=args.retries) as client:
        result = client.depth(
            args.source,
            args.reference,
            intrinsics if len(intrinsics) > 1 else intrinsics[0],
            poses,
            args.pose_convention,
            args.axes,
            unit_scale.metres_per_unit,
            args.working_resolution,
            args.refine_rotations,
        )
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if args.out.suffix.lower() == ".npy":
        data.write_npy(args.out, result.depth)
    else:
        invalid = data.write_depth_png(args.out, result.depth * unit_scale.metres_per_unit)
        if invalid:
            print(f"{invalid} pixels had no valid depth (0 in the PNG)", file=sys.stderr)
    height, width = result.working_resolution
    print(
        f"wrote {args.out} ({result.depth.shape[1]}x{result.depth.shape[0]}, model "
        f"{result.model_id}, working resolution {width} wide x {height} high)"
    )
    if result.rotation_corrections_deg is not None:
        turned = ", ".join(f"{a:.2f}" for a in result.rotation_corrections_deg)
        print(f"references' rotations refined by {turned} degrees")
    if result.depth_scale_correction is not None:
        print(f"depth multiplied by {result.depth_scale_correction:.4f} after refining")
    print(units_line(unit_scale))
    return 0


def _depth_file_option(text: str) -> Path:
    """``--out`` of ``depth``: its suffix picks what is written."""
    path = Path(text)
    if path.suffix.lower() not in (".png", ".npy"):
        raise argparse.ArgumentTypeError(
            f"expected a .png or .npy file, got {text!r} (the suffix picks what is written)"
        )
    return path


def _unit_scale_option(text: str) -> float | str:
    try:
        return parse_unit_scale(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _working_resolution_option(text: str) -> tuple[int, int]:
    """``--working-resolution HxW`` -> (H, W) pixels; the service checks the values."""
    height, x, width = text.lower().partition("x")
    if not (x and height.isdigit() and width.isdigit()):
        raise argparse.ArgumentTypeError(f"expected HxW in pixels such as 288x384, got {text!r}")
    return int(height), int(width)


def request_options() -> argparse.ArgumentParser:
    """What ``depth`` and ``scan`` (and ``mvs2d-batch``) ask of every request:
    --working-resolution and --refine-rotations."""
    options = argparse.ArgumentParser(add_help=False)
    options.add_argument(
        "--working-resolution",
        type=_working_resolution_option,
        metavar="HxW",
        help="the size the network runs at, height x width (multiples of 32; e.g. 480x640: "
        "finer depth, slower); default: the model's (GET /v1/model)",
    )
    options.add_argument(
        "--refine-rotations",
        action="store_true",
        help="for poses off by about a degree (SLAM, phone AR): each reference's rotation is "
        "refined through a first pass's depth and the network runs again where one turned "
        "(from twice the model's default resolution's pixels up, the first pass is at the "
        "default), its depth then multiplied by the factor under which the references match best",
    )
    return options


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
        "--timeout",
        type=positive_number,
        default=default(300.0),
        help="seconds per request (default 300)",
    )
    options.add_argument(
        "--retries",
        type=whole_number(0),
        default=default(3),
        help="retries of 503s and connection errors",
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
    request = request_options()

    one = commands.add_parser(
        "depth", help="depth of one source image", parents=[connection, request]
    )
    one.add_argument("--source", type=Path, required=True)
    one.add_argument(
        "--reference", type=Path, action="append", required=True, help="repeat per reference"
    )
    one.add_argument(
        "--intrinsics",
        type=Path,
        required=True,
        help="3x3 or ScanNet's 4x4 (shared by every view), or one 3x3 per view",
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
    one.add_argument(
        "--unit-scale", type=_unit_scale_option, help=UNIT_SCALE_HELP + " (default 1: metric)"
    )
    one.add_argument(
        "--points3d",
        type=Path,
        help="COLMAP points3D.txt, for --unit-scale auto (in the poses' frame)",
    )
    one.add_argument(
        "--out",
        type=_depth_file_option,
        required=True,
        help=".png (16-bit millimetres of metric depth) or .npy (float32, the poses' unit)",
    )
    one.set_defaults(run=depth_command)

    scan = commands.add_parser(
        "scan",
        help="every frame of a ScanNet-style folder or COLMAP text model",
        parents=[connection, request],
    )
    scan.add_argument("folder")
    scan.add_argument("--out", required=True)
    scan.add_argument(
        "--pose-convention",
        choices=POSE_CONVENTIONS,
        help="of the ScanNet-style pose files (COLMAP is world_to_camera)",
    )
    scan.add_argument(
        "--unit-scale",
        type=_unit_scale_option,
        help=UNIT_SCALE_HELP + " (required for COLMAP; default 1 for a ScanNet-style folder)",
    )
    scan.add_argument(
        "--images", type=Path, help="image folder of a COLMAP model (default FOLDER/images)"
    )
    scan.add_argument(
        "--depths",
        type=Path,
        help="ground-truth depth maps <frame>.png, 16-bit metric mm, for --eval (default FOLDER/depth)",
    )
    scan.add_argument(
        "--references",
        type=whole_number(1),
        default=2,
        help="references per frame, at most: a frame with fewer neighbours that qualify gets "
        "fewer, and the scan names it (default 2)",
    )
    scan.add_argument(
        "--concurrency", type=whole_number(1), default=2, help="requests in flight at once"
    )
    scan.add_argument(
        "--min-confidence", type=share, default=0.0, help="PLY points below are left out"
    )
    scan.add_argument(
        "--eval", action="store_true", help="metrics against depth/*.png where present"
    )
    scan.add_argument(
        "--min-depth", type=positive_number, default=0.3, help="--eval's range (metres)"
    )
    scan.add_argument("--max-depth", type=positive_number, default=10.0)
    scan.add_argument("--axes", default="opencv", choices=AXES, help="camera axes of the poses")
    fusion = scan.add_argument_group("fusion (docs/fusion.md)")
    defaults, mesh_defaults = FusionSettings(), MeshSettings()
    fusion.add_argument("--fuse", action="store_true", help="write OUT/fused.ply")
    fusion.add_argument(
        "--mesh", action="store_true", help="also write OUT/mesh.ply (TSDF; the mesh extra)"
    )
    fusion.add_argument("--fuse-neighbours", type=whole_number(1), default=defaults.neighbours)
    fusion.add_argument(
        "--fuse-agree",
        type=whole_number(0),
        default=defaults.min_agreeing,
        help="neighbours that must agree (0: keep every pixel, averaged with those that agree)",
    )
    fusion.add_argument(
        "--fuse-depth-error",
        type=positive_number,
        default=defaults.max_relative_depth,
        help="relative depth difference for agreement",
    )
    fusion.add_argument(
        "--fuse-pixel-error",
        type=positive_number,
        default=defaults.max_pixel_error,
        help="reprojection distance (pixels) for agreement",
    )
    fusion.add_argument("--fuse-min-confidence", type=share, default=defaults.min_confidence)
    fusion.add_argument(
        "--no-fuse-refine",
        dest="fuse_refine",
        action="store_false",
        help="fuse the depth as it is (default: refined photometrically first; needs Pillow)",
    )
    fusion.add_argument(
        "--mesh-voxel",
        type=positive_number,
        default=mesh_defaults.voxel_m,
        help="TSDF voxel (metres)",
    )
    fusion.add_argument(
        "--mesh-truncation",
        type=positive_number,
        default=mesh_defaults.truncation_m,
        help="TSDF truncation (metres)",
    )
    fusion.add_argument(
        "--mesh-max-depth",
        type=positive_number,
        default=mesh_defaults.max_depth_m,
        help="depths beyond (metres) are not integrated",
    )
    scan.set_defaults(run=scan_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except UsageError as err:
        print(f"mvs2d-client {args.command}: {err}", file=sys.stderr)
        return 2
    except (MVS2DError, OSError, ValueError) as err:
        print(f"mvs2d-client: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
