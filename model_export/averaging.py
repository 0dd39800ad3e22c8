"""``mvs2d-average``: the weighted average of two checkpoints of one network (a "model soup").

Two runs that share a start (a fine-tuning leg and the weights it started from) average into
weights that are often better than either. Every floating tensor is averaged, batch-norm running
statistics included; integer tensors (batch-norm step counts) are taken from the first.
"""

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

import torch

from model_export.arguments import existing_file, output_file
from model_export.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
)
from model_export.mvs2d import MVS2D


def average_checkpoints(first: Path, second: Path, weight: float) -> tuple[MVS2D, dict[str, str]]:
    """``weight * first + (1 - weight) * second``, tensor by tensor, in float32, and the metadata
    that says how it was made. ``weight`` lies strictly between 0 and 1. Raises
    :class:`CheckpointError` when the two checkpoints are not the same network."""
    if not 0.0 < weight < 1.0:
        raise ValueError(f"weight must lie strictly between 0 and 1, got {weight}")
    a, b = load_checkpoint(first), load_checkpoint(second)
    a_fields, b_fields = asdict(a.config), asdict(b.config)
    differing = sorted(key for key in a_fields if a_fields[key] != b_fields[key])
    if differing:
        shown = ", ".join(f"{key} {a_fields[key]!r} vs {b_fields[key]!r}" for key in differing)
        raise CheckpointError(f"{first} and {second} are not the same network: {shown}")
    b_state = b.state_dict()
    averaged = {
        name: weight * tensor + (1.0 - weight) * b_state[name]
        if tensor.is_floating_point()
        else tensor
        for name, tensor in a.state_dict().items()
    }
    model = MVS2D(a.config)
    model.load_state_dict(averaged)
    return model.eval(), _provenance(first, second, weight)


def _provenance(first: Path, second: Path, weight: float) -> dict[str, str]:
    """The averaged checkpoint's ``weights`` and ``training_data`` metadata. Where the second
    run continued the first (its ``weights`` starts with the first's), only the continuation is
    spelled out."""
    a, b = read_checkpoint_metadata(first), read_checkpoint_metadata(second)
    a_weights, b_weights = a.get("weights", first.name), b.get("weights", second.name)
    share = f"{weight:g} of these tensors and {1.0 - weight:g} of"
    prefix = a_weights + "; then "
    if b_weights.startswith(prefix):
        tail = b_weights.removeprefix(prefix)
        weights = f"{a_weights}; then (mvs2d-average) {share} the same continued by: {tail}"
    else:
        weights = (
            f"(mvs2d-average) {weight:g} of [{a_weights}] and {1.0 - weight:g} of [{b_weights}]"
        )
    data = [a.get("training_data"), b.get("training_data")]
    extra = {"weights": weights}
    kept = [text for text in dict.fromkeys(data) if text]
    if kept:
        extra["training_data"] = "; and ".join(kept)
    return extra


def main(argv: list[str] | None = None) -> int:
    """``mvs2d-average FIRST SECOND --weight W --out FILE``."""
    parser = argparse.ArgumentParser(
        prog="mvs2d-average",
        description="Average two mvs2d checkpoints of the same network, tensor by tensor: "
        "W * FIRST + (1 - W) * SECOND (batch-norm statistics included).",
    )
    parser.add_argument("first", type=existing_file, help="an mvs2d .safetensors checkpoint")
    parser.add_argument("second", type=existing_file, help="one of the same variant and config")
    parser.add_argument(
        "--weight", type=float, default=0.5, help="FIRST's share, strictly between 0 and 1"
    )
    parser.add_argument("--out", type=output_file, required=True, help="output .safetensors")
    parser.add_argument("--fp16", action="store_true", help="store floating tensors as float16")
    args = parser.parse_args(argv)
    try:
        model, extra = average_checkpoints(args.first, args.second, args.weight)
    except ValueError as err:  # a CheckpointError, or a weight outside (0, 1)
        print(f"mvs2d-average: {err}", file=sys.stderr)
        return 2
    save_checkpoint(
        model, args.out, dtype=torch.float16 if args.fp16 else torch.float32, extra=extra
    )
    print(f"wrote {args.out}: {args.weight:g} x {args.first} + {1 - args.weight:g} x {args.second}")
    return 0
