"""The settings of a training run: defaults, then a TOML file, then command-line flags."""

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

from model_export.config import get_config
from model_export.data.synthetic import Framing
from model_export.training.precision import PRECISIONS
from mvs2d_contract.onnx_io import side_problem

LR_SCHEDULES = ("constant", "cosine")
DEPTH_LOSSES = ("l1", "relative")
LEAST_COUNTS = {
    "steps": 0,
    "batch_size": 1,
    "warmup_steps": 0,
    "views": 2,
    "num_workers": 0,
    "log_every": 1,
    "validate_every": 1,
    "checkpoint_every": 1,
    "validation_samples": 1,
    "scene_pool": 0,
}
"""The whole-number settings and the least value each takes (a source and a reference: 2 views)."""
KIND_NAMES = {bool: "true or false", int: "a whole number", float: "a number", str: "a string"}


@dataclass(frozen=True)
class TrainConfig:
    variant: str = "scannet"
    steps: int = 1000
    batch_size: int = 4
    learning_rate: float = 2e-4
    lr_schedule: str = "constant"
    """``constant``, or ``cosine``: linear warm-up over ``warmup_steps``, then cosine decay to
    ``min_lr_ratio`` x the rate at ``steps`` (a function of the step: resuming keeps it)."""
    warmup_steps: int = 0
    min_lr_ratio: float = 0.05
    depth_loss: str = "l1"
    """``l1``: |d - gt| in the depth unit (a far pixel's error weighs more than a near one's of
    the same relative size), or ``relative``: |d - gt| / gt, the per-pixel error AbsRel averages
    (not for variants with the confidence head, whose Laplacian scale is in depth units)."""
    pose_noise_degrees: float = 0.0
    """Augmentation: each training reference is turned by up to this many degrees..."""
    pose_noise_metres: float = 0.0
    """...and moved by up to this far (uniform magnitudes, random directions; the source is
    kept; ``model_export.data.pose_noise``). The ground truth stays that of the true poses."""
    height: int = 192
    width: int = 256
    views: int = 3
    precision: str = "auto"
    """``fp32``, ``bf16`` (autocast) or ``auto`` (bf16 on CUDA and on CPUs with bf16 matmul)."""
    compile: bool = False
    """``torch.compile`` the network (``MVS2D.forward_sampled``) for the training steps: 1.34x
    faster steps on a 2-core CPU (0.74 vs 0.98 s, bf16, batch 4 at 192x256) after a compile of
    about 2 min per input shape. Off by default: fused kernels round differently, so a run that
    switches it on or off does not repeat its eager steps bit for bit."""
    num_workers: int = 1
    log_every: int = 20
    validate_every: int = 500
    checkpoint_every: int = 100
    validation_samples: int = 24
    out_dir: str = "runs/train"
    init_official: str = ""
    """Fine-tune from an original release checkpoint (model.pth) of ``variant``."""
    init_checkpoint: str = ""
    """Fine-tune from one of our safetensors checkpoints (of ``variant``, unless init_partial)."""
    init_partial: bool = False
    """Start ``variant`` from an ``init_checkpoint`` of a smaller variant: every tensor of the
    checkpoint is copied (each must exist in ``variant`` with the same shape), the tensors only
    ``variant`` has keep the seeded init; e.g. ``scannet_robust`` from a ``scannet`` checkpoint."""
    seed: int = 0
    scene_pool: int = 0
    """0: every sample a new scene; P > 0: training repeats the first P seeds (see sample_cache)."""
    sample_cache: str = ""
    """Folder of rendered samples (``SampleCache``); "" renders every sample anew."""
    framings: str = ""
    """Comma-separated framings the steps cycle through: ``HxW`` whole frames or ``HxW@HxW``
    windows of larger frames (``model_export.data.synthetic.Framing``); "" = whole
    ``height`` x ``width`` frames."""

    def __post_init__(self) -> None:
        for field in fields(self):  # a TOML file can hold any type
            value = getattr(self, field.name)
            if not _is_of(value, field.type):
                raise ValueError(f"{field.name} must be {KIND_NAMES[field.type]}, got {value!r}")
        if self.init_partial and not self.init_checkpoint:
            raise ValueError("init_partial needs an init_checkpoint")
        get_config(self.variant)  # refuses an unknown variant, naming the known ones
        for name, least in LEAST_COUNTS.items():
            value = getattr(self, name)
            if value < least:
                raise ValueError(f"{name} must be a whole number >= {least}, got {value!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.depth_loss not in DEPTH_LOSSES:
            raise ValueError(f"depth_loss must be one of {DEPTH_LOSSES}, got {self.depth_loss!r}")
        if self.depth_loss == "relative" and get_config(self.variant).confidence_head:
            raise ValueError(
                f"depth_loss 'relative' does not go with {self.variant}'s confidence head "
                "(its Laplacian scale is in depth units): use 'l1'"
            )
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not 0 < self.learning_rate < math.inf:
            raise ValueError(f"learning_rate must be finite and > 0, got {self.learning_rate!r}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
        if not (0 <= self.pose_noise_degrees < math.inf and 0 <= self.pose_noise_metres < math.inf):
            raise ValueError("pose noise must be finite and >= 0")
        for name in ("height", "width"):
            problem = side_problem(name, getattr(self, name))
            if problem:
                raise ValueError(problem)
        for framing in training_framings(self):  # refuses a malformed list
            for name, side in zip(("height", "width"), framing.size, strict=True):
                problem = side_problem(name, side)
                if problem:
                    raise ValueError(f"framing {framing}: {problem}")


def _is_of(value: object, kind: type) -> bool:
    """Whether a setting's ``value`` is of its declared ``kind`` (an int is a float, a bool is
    neither)."""
    if isinstance(value, bool) or kind is bool:
        return isinstance(value, bool) and kind is bool
    return isinstance(value, int | float) if kind is float else isinstance(value, kind)


def training_framings(config: "TrainConfig") -> tuple[Framing, ...]:
    """The framings of ``config.framings`` (empty: the datasets' default whole frames)."""
    return tuple(Framing.parse(item) for item in config.framings.split(",") if item.strip())


def learning_rate_at(config: TrainConfig, step: int) -> float:
    """The learning rate of (0-based) ``step``."""
    if config.lr_schedule == "constant":
        return config.learning_rate
    if step < config.warmup_steps:
        return config.learning_rate * (step + 1) / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / span)
    floor = config.min_lr_ratio
    return config.learning_rate * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def load_train_config(path: Path | None, overrides: dict[str, object]) -> TrainConfig:
    """Defaults, then the TOML file, then the non-None flag values."""
    values: dict[str, object] = {}
    if path is not None:
        try:
            values.update(tomllib.loads(path.read_text()))
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{path}: not TOML ({err})") from None
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{path}: unknown settings {unknown}; known: {sorted(known)}")
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**values)
