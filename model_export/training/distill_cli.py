"""The ``mvs2d-distill`` command line: every DistillConfig setting is also a flag."""

import argparse
import logging
import sys
from dataclasses import fields
from pathlib import Path

from model_export.arguments import output_file
from model_export.checkpoint import CheckpointError
from model_export.training.distill import DistillConfig, distill


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mvs2d-distill",
        description="Distil a checkpoint's reference keys into a slim trunk of their own "
        "(a trunk file for mvs2d-export --reference-trunk).",
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="the teacher (safetensors)")
    parser.add_argument("--out", type=output_file, required=True, help="the trunk file to write")
    parser.add_argument(
        "--run-dir", type=Path, required=True, help="scene pool, settings and run state"
    )
    parser.add_argument("--resume", action="store_true", help="continue run-dir/last.pt")
    parser.add_argument("--workers", type=int, default=2, help="processes rendering the pool")
    parser.add_argument(
        "--init-trunk",
        type=Path,
        help="start from this trunk file (distilled for the same checkpoint) instead of random",
    )
    for f in fields(DistillConfig):
        parser.add_argument(
            f"--{f.name.replace('_', '-')}", dest=f.name, type=f.type, default=f.default
        )
    args = vars(parser.parse_args(argv))
    teacher, out, run_dir, resume, workers, init_trunk = (
        args.pop(k) for k in ("checkpoint", "out", "run_dir", "resume", "workers", "init_trunk")
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        config = DistillConfig(**args)
        written = distill(teacher, config, run_dir, out, workers, resume, init_trunk)
    except (CheckpointError, ValueError) as err:
        print(f"mvs2d-distill: {err}", file=sys.stderr)
        return 2
    print(f"wrote {written}")
    return 0
