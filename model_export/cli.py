"""Command-line entry points of the training side."""

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import torch

from model_export.arguments import output_file
from model_export.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
    strict_load,
)
from model_export.config import RELEASE_VARIANTS, VARIANTS, MVS2DConfig
from model_export.mvs2d import MVS2D
from model_export.official import load_official_checkpoint
from mvs2d_contract.sampling import LINE


def _without_band(config: MVS2DConfig) -> MVS2DConfig:
    """``config`` with its name and band left out: what two variants must share to run the
    same tensors."""
    return replace(config, variant="", band_layers=(), band_offsets=LINE)


def rehouse(path: Path, variant: str) -> tuple[MVS2D, dict[str, str]]:
    """One of our checkpoints' tensors in a ``variant`` network that differs from its own only in
    where it samples a band (e.g. ``scannet_robust_band`` weights run on the line alone as
    ``scannet_robust``), and the metadata that says so. Raises :class:`CheckpointError` when the
    variant needs other tensors."""
    source = load_checkpoint(path)
    target = VARIANTS[variant]
    own = VARIANTS.get(source.config.variant)
    if own is None or _without_band(own) != _without_band(target):
        raise CheckpointError(
            f"{path} holds {source.config.variant} weights; {variant} differs from it in more "
            "than its band, so its tensors would not mean the same"
        )
    config = replace(
        source.config,
        variant=variant,
        band_layers=target.band_layers,
        band_offsets=target.band_offsets,
    )
    model = MVS2D(config)
    strict_load(model, source.state_dict(), str(path))
    metadata = read_checkpoint_metadata(path)
    extra = {key: metadata[key] for key in ("training_data",) if key in metadata}
    extra["weights"] = (
        f"{metadata.get('weights', path.name)}; its tensors run as {variant} "
        f"(mvs2d-convert, from {source.config.variant})"
    )
    return model.eval(), extra


def convert_main(argv: list[str] | None = None) -> int:
    """``mvs2d-convert``: an original release ``model.pth``, or one of our checkpoints in another
    variant with the same tensors, -> our safetensors checkpoint."""
    parser = argparse.ArgumentParser(
        prog="mvs2d-convert",
        description="Convert an original MVS2D model.pth to an mvs2d safetensors checkpoint, or "
        "run an mvs2d checkpoint's tensors as another variant that only samples another band "
        "(e.g. scannet_robust_band weights as scannet_robust).",
    )
    sources = parser.add_mutually_exclusive_group(required=True)
    sources.add_argument("--official-checkpoint", type=Path, help="model.pth")
    sources.add_argument("--checkpoint", type=Path, help="an mvs2d .safetensors checkpoint")
    parser.add_argument("--variant", required=True, choices=sorted(VARIANTS))
    parser.add_argument("--out", type=output_file, required=True, help="output .safetensors path")
    parser.add_argument("--fp16", action="store_true", help="store floating tensors as float16")
    args = parser.parse_args(argv)
    if args.official_checkpoint and args.variant not in RELEASE_VARIANTS:
        parser.error(
            f"--variant {args.variant} is not a release variant: "
            f"--official-checkpoint takes one of {sorted(RELEASE_VARIANTS)}"
        )
    try:
        if args.checkpoint:
            model, extra = rehouse(args.checkpoint, args.variant)
        else:
            model = load_official_checkpoint(args.official_checkpoint, args.variant)
            name = args.official_checkpoint.name
            extra = {"weights": f"original MVS2D release checkpoint {name} ({args.variant})"}
    except CheckpointError as err:
        print(f"mvs2d-convert: {err}", file=sys.stderr)
        return 2
    dtype = torch.float16 if args.fp16 else torch.float32
    save_checkpoint(model, args.out, dtype=dtype, extra=extra)
    count = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out} ({args.variant}, {count:,} parameters)")
    return 0
