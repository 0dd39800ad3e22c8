"""bf16 autocast vs fp32 training, side by side: the same start, the same batches, one process.

    python benchmarks/train_precision.py --init-checkpoint runs/start.safetensors --steps 60

Each precision fine-tunes ``--init-checkpoint`` for ``--steps`` steps of ``--config``'s data (a
fresh Adam each, so both see exactly the same batches in the same order) through
``mvs2d-train``'s own loop, then both are scored on the validation samples. Prints seconds per
step (the first LOG_EVERY steps left out as warm-up), the bf16/fp32 ratio, the mean of the logged
losses, and validation AbsRel / delta < 1.25 of the start and of each result. Not part of CI.
"""

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model_export.checkpoint import load_checkpoint  # noqa: E402
from model_export.training.loop import train  # noqa: E402
from model_export.training.settings import load_train_config  # noqa: E402
from model_export.training.validation import validate  # noqa: E402

LOG_EVERY = 10


def read_log(log: Path) -> tuple[float, float, dict[str, float]]:
    """Mean step time after the first LOG_EVERY steps, mean logged loss and the last validation
    metrics, from mvs2d-train's log."""
    records = [json.loads(line) for line in log.read_text().splitlines()]
    timed = [r for r in records if "seconds" in r]
    first, last = timed[0], timed[-1]
    validation = [r["validation"] for r in records if "validation" in r][-1]
    seconds = (last["seconds"] - first["seconds"]) / (last["step"] - first["step"])
    return seconds, sum(r["loss"] for r in timed) / len(timed), validation


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs/scannet_synthetic.toml")
    parser.add_argument("--init-checkpoint", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    base = load_train_config(args.config, {})
    start = validate(load_checkpoint(args.init_checkpoint), base, torch.device("cpu"))
    rows = {"start": (float("nan"), float("nan"), start)}
    with tempfile.TemporaryDirectory() as folder:
        for precision in ("fp32", "bf16"):
            config = replace(
                base,
                precision=precision,
                init_checkpoint=str(args.init_checkpoint),
                steps=args.steps,
                log_every=LOG_EVERY,
                checkpoint_every=args.steps,
                validate_every=args.steps,
                out_dir=str(Path(folder) / precision),
            )
            train(config)
            rows[precision] = read_log(Path(config.out_dir) / "log.jsonl")
    print(f"\n{args.steps} steps of batch {base.batch_size} at {base.width}x{base.height}:")
    print(f"{'':8} {'s/step':>8} {'mean loss':>10} {'AbsRel':>8} {'d<1.25':>8}")
    for name, (seconds, loss, m) in rows.items():
        print(f"{name:8} {seconds:8.3f} {loss:10.4f} {m['abs_rel']:8.4f} {m['delta_1.25']:8.4f}")
    print(f"bf16 / fp32 time per step: {rows['bf16'][0] / rows['fp32'][0]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
