"""The settings of a training run: defaults, then a TOML file, then command-line flags."""

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path


@dataclass(frozen=True)
class TrainConfig:
    variant: str = "scannet"
    steps: int = 1000
    batch_size: int = 4
    learning_rate: float = 2e-4
    height: int = 192
    width: int = 256
    views: int = 3
    precision: str = "auto"
    """``fp32``, ``bf16`` (autocast) or ``auto`` (bf16 on CUDA and on CPUs with bf16 matmul)."""
    num_workers: int = 1
    log_every: int = 20
    validate_every: int = 500
    checkpoint_every: int = 100
    validation_samples: int = 24
    out_dir: str = "runs/train"
    init_official: str = ""
    """Fine-tune from an original release checkpoint (model.pth) of ``variant``."""
    init_checkpoint: str = ""
    """Fine-tune from one of our safetensors checkpoints."""
    seed: int = 0
    scene_pool: int = 0
    """0: every sample a new scene; P > 0: training repeats the first P seeds (see sample_cache)."""
    sample_cache: str = ""
    """Folder of rendered samples (``SampleCache``); "" renders every sample anew."""


def load_train_config(path: Path | None, overrides: dict[str, object]) -> TrainConfig:
    """Defaults, then the TOML file, then the non-None flag values."""
    values: dict[str, object] = {}
    if path is not None:
        values.update(tomllib.loads(path.read_text()))
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{path}: unknown settings {unknown}; known: {sorted(known)}")
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**values)
