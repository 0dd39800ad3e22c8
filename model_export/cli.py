"""Command-line entry points of the training side."""

import argparse
import sys
from pathlib import Path

import torch

from model_export.checkpoint import CheckpointError, save_checkpoint
from model_export.config import RELEASE_VARIANTS
from model_export.official import load_official_checkpoint


def convert_main(argv: list[str] | None = None) -> int:
    """``mvs2d-convert``: an original release ``model.pth`` -> our safetensors checkpoint."""
    parser = argparse.ArgumentParser(
        prog="mvs2d-convert",
        description="Convert an original MVS2D model.pth to an mvs2d safetensors checkpoint.",
    )
    parser.add_argument("--official-checkpoint", type=Path, required=True, help="model.pth")
    parser.add_argument("--variant", required=True, choices=sorted(RELEASE_VARIANTS))
    parser.add_argument("--out", type=Path, required=True, help="output .safetensors path")
    parser.add_argument("--fp16", action="store_true", help="store floating tensors as float16")
    args = parser.parse_args(argv)
    try:
        model = load_official_checkpoint(args.official_checkpoint, args.variant)
    except CheckpointError as err:
        print(f"mvs2d-convert: {err}", file=sys.stderr)
        return 2
    weights = f"original MVS2D release checkpoint {args.official_checkpoint.name} ({args.variant})"
    dtype = torch.float16 if args.fp16 else torch.float32
    save_checkpoint(model, args.out, dtype=dtype, extra={"weights": weights})
    count = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out} ({args.variant}, {count:,} parameters)")
    return 0
