"""What a checkpoint's weights are: where its run started and how it trained."""

from pathlib import Path

from model_export.checkpoint import read_checkpoint_metadata
from model_export.training.settings import TrainConfig

TRAINING_DATA = (
    "synthetic rendered rooms and object clutter (model_export.data; scikit-image photos and "
    "procedural textures), 3-view groups, 5-50 cm baselines"
)


def starting_point(config: TrainConfig) -> str:
    """What the run's first weights are ("" = random init), read when the run starts and kept
    in its state, so that a later change to the initial file cannot change the record."""
    if config.init_official:
        return f"original release checkpoint {Path(config.init_official).name}"
    if config.init_checkpoint:
        weights = read_checkpoint_metadata(config.init_checkpoint).get("weights", "unknown")
        if config.init_partial:
            return f"{weights}, its tensors in a {config.variant} network (the rest fresh)"
        return weights
    return ""


def recipe(config: TrainConfig) -> str:
    """How the run's steps were drawn and weighted: framings, pose noise and learning rate,
    e.g. ``192x256 frames; lr 0.0002 constant``."""
    parts = [
        f"framings {config.framings}"
        if config.framings
        else f"{config.height}x{config.width} frames"
    ]
    if config.pose_noise_degrees or config.pose_noise_metres:
        parts.append(
            f"reference poses perturbed by up to {config.pose_noise_degrees:g} deg and "
            f"{config.pose_noise_metres * 100:g} cm"
        )
    if config.depth_loss != "l1":
        parts.append(f"{config.depth_loss} depth loss")
    parts.append(f"lr {config.learning_rate:g} {config.lr_schedule}")
    return "; ".join(parts)


def provenance(config: TrainConfig, step: int, start: str) -> str:
    """What a checkpoint of this run at ``step`` is: its ``start`` and its training."""
    scenes = f"a pool of {config.scene_pool}" if config.scene_pool else "fresh"
    trained = (
        f"{step} steps of batch {config.batch_size} on {scenes} synthetic scenes ({recipe(config)})"
    )
    return (
        f"{start}; then mvs2d-train {trained}" if start else f"mvs2d-train from scratch, {trained}"
    )


def checkpoint_metadata(config: TrainConfig, step: int, start: str) -> dict[str, str]:
    """The ``weights`` and ``training_data`` entries every checkpoint of the run carries."""
    return {"weights": provenance(config, step, start), "training_data": TRAINING_DATA}
