"""The training side of mvs2d: the MVS2D network, checkpoints, data, training, evaluation, export."""

from model_export.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from model_export.config import DEPTH_CODES, VARIANTS, MVS2DConfig, get_config
from model_export.mvs2d import MVS2D
from model_export.official import load_official_checkpoint


def build_model(variant: str, **overrides: object) -> MVS2D:
    """A freshly initialised network of the release ``variant`` (``scannet``, ``scannet_robust``,
    ``demon``, ``dtu``, ``mono``), with optional config overrides such as
    ``depth_code="cosine"``."""
    return MVS2D(get_config(variant, **overrides))


__all__ = [
    "DEPTH_CODES",
    "MVS2D",
    "VARIANTS",
    "CheckpointError",
    "MVS2DConfig",
    "build_model",
    "get_config",
    "load_checkpoint",
    "load_official_checkpoint",
    "save_checkpoint",
]
