"""The matching logits' two layouts and the chunking give the numbers of the plain definition:
dot each source pixel's query with the reference keys bilinearly sampled at its hypotheses."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from model_export.attention import join_band, layout_for, sampled_logits, similarity_logits
from model_export.config import VARIANTS
from model_export.mvs2d import MVS2D

BATCH, VIEWS, CHANNELS, DEPTHS, HEIGHT, WIDTH = 2, 3, 8, 7, 5, 6


def inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """query [B, c, h, w], keys [B, N, c, h, w] and a grid [B, N, D, h, w, 2] whose points lie
    inside, across the edges (bilinear taps half outside) and far outside (2, as the contract
    writes them)."""
    generator = torch.Generator().manual_seed(seed)
    query = torch.randn(BATCH, CHANNELS, HEIGHT, WIDTH, generator=generator)
    keys = torch.randn(BATCH, VIEWS, CHANNELS, HEIGHT, WIDTH, generator=generator)
    grid = torch.rand(BATCH, VIEWS, DEPTHS, HEIGHT, WIDTH, 2, generator=generator) * 2.4 - 1.2
    grid[:, :, 0] = 2.0
    return query, keys, grid


def plain_logits(query: torch.Tensor, keys: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """[B, N, D, h, w]: one hypothesis and one view at a time, straight from the definition."""
    out = torch.empty(grid.shape[:5])
    for view in range(grid.shape[1]):
        for depth in range(grid.shape[2]):
            sampled = F.grid_sample(
                keys[:, view],
                grid[:, view, depth],
                mode="bilinear",
                padding_mode="zeros",
                align_corners=True,
            )  # [B, c, h, w]
            out[:, view, depth] = (query * sampled).sum(1)
    return out


@pytest.mark.parametrize("per_chunk", [1, 3, 4, DEPTHS])
def test_sampled_logits_in_chunks_equal_the_definition(per_chunk: int) -> None:
    query, keys, grid = inputs()
    expected = plain_logits(query, keys, grid)
    got = sampled_logits(query, keys, grid, per_chunk)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_similarity_logits_equal_the_definition_and_have_its_gradients() -> None:
    query, keys, grid = inputs(seed=1)
    query.requires_grad_(True)
    keys.requires_grad_(True)
    weights = torch.randn(grid.shape[:5])
    expected = plain_logits(query, keys, grid)
    expected_grads = torch.autograd.grad((expected * weights).sum(), (query, keys))
    got = similarity_logits(query, keys, grid)
    grads = torch.autograd.grad((got * weights).sum(), (query, keys))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    for ours, theirs in zip(grads, expected_grads, strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


def test_similarity_is_chosen_only_where_its_largest_map_fits_the_sampled_memory() -> None:
    # 2048 / 32 = 64: a 64 x 64 reference map against c x D = 4096 samples per source pixel.
    assert layout_for(128, 32, 32) == "similarity"
    assert layout_for(127, 32, 32) == "sampled"
    assert layout_for(64, 32, 16) == "sampled"  # 128 x 128 = 16384 > 2048
    layouts = {
        name: {stage: module.layout for stage, module in MVS2D(VARIANTS[name]).attention.items()}
        for name in ("scannet", "scannet_robust")
    }
    assert layouts == {
        "scannet": {"layer2": "sampled"},
        "scannet_robust": {"layer2": "sampled", "layer3": "sampled", "layer4": "similarity"},
    }


def test_a_band_joins_its_samples_as_one_softmax_over_all_of_them() -> None:
    """softmax over hypotheses of the joined logits = the softmax over every band sample, summed
    over each hypothesis' samples; a band of 1 leaves the logits as they are (the release)."""
    logits = torch.randn(BATCH, VIEWS, DEPTHS * 3, HEIGHT, WIDTH) * 4
    joined = join_band(logits, 3)
    assert joined.shape == (BATCH, VIEWS, DEPTHS, HEIGHT, WIDTH)
    over_samples = logits.softmax(dim=2).unflatten(2, (DEPTHS, 3)).sum(3)
    torch.testing.assert_close(joined.softmax(dim=2), over_samples, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(joined, logits.unflatten(2, (DEPTHS, 3)).logsumexp(3))
    logits.requires_grad_(True)
    (grad,) = torch.autograd.grad((join_band(logits, 3) * 1.0).sum(), logits)
    torch.testing.assert_close(grad, logits.unflatten(2, (DEPTHS, 3)).softmax(3).flatten(2, 3))
    assert join_band(logits, 1) is logits


@pytest.mark.parametrize(
    ("variant", "offsets"),
    [("scannet_robust_band", (-1.0, 0.0, 1.0)), ("scannet_robust_half_band", (-0.5, 0.0, 0.5))],
)
def test_the_band_variants_sample_three_times_at_layer2_only(
    variant: str, offsets: tuple[float, ...]
) -> None:
    model = MVS2D(VARIANTS[variant])
    assert {stage: m.band for stage, m in model.attention.items()} == {
        "layer2": 3,
        "layer3": 1,
        "layer4": 1,
    }
    assert [model.config.sampling_offsets(s) for s in model.attention] == [offsets, (0.0,), (0.0,)]
    assert set(model.state_dict()) == set(MVS2D(VARIANTS["scannet_robust"]).state_dict())
    with pytest.raises(ValueError, match="band_layers must be among attention_layers"):
        replace(VARIANTS["scannet"], band_layers=("layer3",))
    with pytest.raises(ValueError, match="band_offsets must hold 0"):
        replace(VARIANTS["scannet"], band_layers=("layer2",), band_offsets=(-1.0, 1.0))
