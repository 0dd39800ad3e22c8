"""The samples a run trains and validates on, and the rendering of its scene pool."""

from model_export.data.synthetic import SampleCache, SyntheticDataset, fill_cache
from model_export.training.settings import TrainConfig, training_framings

VALIDATION_SEED_BASE = 900_000_000
"""Validation seeds: disjoint from training (steps never reach them) and from the test split."""


def _cache(config: TrainConfig) -> SampleCache | None:
    return SampleCache(config.sample_cache) if config.sample_cache else None


def training_dataset(config: TrainConfig) -> SyntheticDataset:
    """Step s, sample j has index s * batch_size + j."""
    return SyntheticDataset(
        "train",
        config.steps * config.batch_size,
        config.views,
        (config.height, config.width),
        offset=config.seed * 10_000_000,
        scene_pool=config.scene_pool,
        cache=_cache(config),
        framings=training_framings(config),
        batch_size=config.batch_size,
    )


def validation_dataset(config: TrainConfig) -> SyntheticDataset:
    return SyntheticDataset(
        "train",
        config.validation_samples,
        config.views,
        (config.height, config.width),
        offset=VALIDATION_SEED_BASE,
        cache=_cache(config),
    )


def render_pool(config: TrainConfig, workers: int) -> int:
    """Render the training pool and the validation samples into ``sample_cache``; returns how
    many were missing."""
    if not config.sample_cache or not config.scene_pool:
        raise ValueError("rendering a pool needs scene_pool > 0 and a sample_cache folder")
    return fill_cache([training_dataset(config), validation_dataset(config)], workers)
