"""``mvs2d-batch FOLDER... --out OUT --pose-convention C``: depth for every frame of the folders
on Ray Data (local Ray by default, ``--address`` joins a cluster), the files ``mvs2d-client scan``
writes, frames already done skipped, a progress bar and a summary."""

import argparse
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from mvs2d_batch.plan import plan
from mvs2d_batch.run import RequestOptions, run
from mvs2d_client.cli import request_options
from mvs2d_client.option_types import share, whole_number
from mvs2d_client.scale import parse_unit_scale
from mvs2d_client.scene import AXES, POSE_CONVENTIONS
from mvs2d_contract.runtime import PRECISIONS, PROVIDERS
from service.preprocess import check_working_resolution
from service.settings import BUNDLED_MODEL


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mvs2d-batch", description=__doc__.split("\n")[0], parents=[request_options()]
    )
    parser.add_argument(
        "folders", nargs="+", type=Path, help="ScanNet-style folders or COLMAP text models"
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="OUT (one folder) or OUT/<name> (several)"
    )
    parser.add_argument("--pose-convention", choices=POSE_CONVENTIONS)
    parser.add_argument("--axes", default="opencv", choices=AXES, help="camera axes of the poses")
    parser.add_argument(
        "--unit-scale", type=parse_unit_scale, help="metres per pose unit, or auto (COLMAP)"
    )
    parser.add_argument("--images", type=Path, help="image folder of a COLMAP model")
    parser.add_argument(
        "--references",
        type=whole_number(1),
        default=2,
        help="references per frame, at most (frames given fewer are named in a warning)",
    )
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    parser.add_argument("--address", help="a Ray cluster to join (default: start Ray locally)")
    parser.add_argument("--replicas", type=whole_number(1), default=1, help="engines (Ray actors)")
    parser.add_argument(
        "--threads",
        type=whole_number(0),
        default=max(1, (os.cpu_count() or 2)),
        help="per engine (0: one per core)",
    )
    parser.add_argument("--provider", default="auto", choices=("auto", *PROVIDERS))
    parser.add_argument("--precision", default="auto", choices=("auto", *PRECISIONS))
    parser.add_argument(
        "--min-confidence", type=share, default=0.0, help="PLY points below are left out"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.working_resolution is not None:
            check_working_resolution(args.working_resolution)
        todo = plan(
            args.folders,
            args.out,
            args.pose_convention,
            args.unit_scale,
            args.images,
            args.references,
            args.axes,
            args.working_resolution,
            args.refine_rotations,
            args.min_confidence,
        )
    except (ValueError, OSError) as err:  # UsageError is a ValueError
        print(f"mvs2d-batch: {err}", file=sys.stderr)
        return 2
    for warning in todo.warnings:
        print(f"mvs2d-batch: warning: {warning}", file=sys.stderr)
    started = time.perf_counter()
    failed, written, engine_seconds = list(todo.failed), 0, 0.0
    if todo.rows:
        import ray

        ray.init(
            address=args.address,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
        initialised = time.perf_counter()
        first = None
        with tqdm(total=len(todo.rows), unit="frame", file=sys.stderr) as progress:
            for result in run(
                todo.rows,
                args.model,
                args.replicas,
                args.threads,
                args.provider,
                args.precision,
                args.min_confidence,
                RequestOptions(args.working_resolution, args.refine_rotations),
            ):
                first = first or time.perf_counter()
                engine_seconds += result["seconds"]
                if result["warnings"]:
                    progress.write(f"mvs2d-batch: {result['name']}: {result['warnings']}")
                if result["error"]:
                    failed.append(f"{result['name']}: {result['error']}")
                else:
                    written += 1
                progress.set_postfix_str(result["name"])
                progress.update(1)
        ray.shutdown()
        print(
            f"Ray: {initialised - started:.1f} s to start, {(first or initialised) - initialised:.1f} s to the "
            f"first frame; inference took {engine_seconds:.1f} s in the engines"
        )
    elapsed = time.perf_counter() - started
    print(
        f"{written} frames written, {todo.skipped} already done, {len(failed)} failed in {elapsed:.1f} s"
        + (f" ({written / elapsed:.2f} frames/s)" if written else "")
    )
    for line in failed:
        print(f"  failed {line}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
