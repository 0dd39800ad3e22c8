"""The ``mvs2d-train`` command line: every TrainConfig setting is also a flag."""

import argparse
import logging
import sys
from dataclasses import fields
from pathlib import Path

from model_export import training
from model_export.arguments import output_file
from model_export.checkpoint import CheckpointError
from model_export.training.datasets import render_pool
from model_export.training.loop import snapshot, train
from model_export.training.settings import TrainConfig, load_train_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mvs2d-train", description=training.__doc__.split("\n")[0]
    )
    parser.add_argument("--config", type=Path, help="TOML file of TrainConfig settings")
    parser.add_argument("--resume", action="store_true", help="continue out_dir/last.pt")
    parser.add_argument(
        "--snapshot", type=output_file, help="only write out_dir/last.pt as fp16 safetensors here"
    )
    parser.add_argument(
        "--stop-at",
        type=_at_least_one,
        metavar="STEP",
        help="save the run state after STEP and stop (a run split over sessions; --resume goes on)",
    )
    parser.add_argument(
        "--render-pool",
        type=_at_least_one,
        metavar="WORKERS",
        help="first render the scene pool into sample_cache with this many processes",
    )
    for f in fields(TrainConfig):
        kind = {int: int, float: float, bool: _switch}.get(f.type, str)
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None)
    args = vars(parser.parse_args(argv))
    config_path, resume, snapshot_path, pool_workers, stop_at = (
        args.pop("config"),
        args.pop("resume"),
        args.pop("snapshot"),
        args.pop("render_pool"),
        args.pop("stop_at"),
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        config = load_train_config(config_path, args)
    except (ValueError, TypeError, OSError) as err:  # TOMLDecodeError is a ValueError
        parser.error(str(err))
    if snapshot_path is not None:
        step = snapshot(Path(config.out_dir), snapshot_path)
        print(f"wrote {snapshot_path} (step {step})")
        return 0
    if pool_workers is not None:
        try:
            rendered = render_pool(config, pool_workers)
        except ValueError as err:  # no pool to render (checked before any rendering)
            parser.error(f"--render-pool: {err}")
        print(f"rendered {rendered} samples into {config.sample_cache}")
    try:
        final = train(config, resume=resume, stop_at=stop_at)
    except CheckpointError as err:  # an init checkpoint that is missing or not of the variant
        print(f"mvs2d-train: {err}", file=sys.stderr)
        return 2
    print(f"wrote {final}")
    return 0


def _switch(text: str) -> bool:
    """A boolean setting's flag value: true/false (or yes/no, 1/0)."""
    value = text.strip().lower()
    if value in ("true", "yes", "1"):
        return True
    if value in ("false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _at_least_one(text: str) -> int:
    """A step or worker count: a whole number >= 1."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return int(text)
