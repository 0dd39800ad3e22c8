"""One model instance takes any view count and size; batching changes nothing."""

import pytest
import torch

from fixtures import deterministic_model
from scenes import random_scene


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return deterministic_model("scannet")


def test_two_scenes_in_one_batch_equal_each_alone(model: torch.nn.Module) -> None:
    a, b = random_scene(96, 128, 2, seed=1), random_scene(96, 128, 2, seed=2)
    batched = [torch.cat([x, y]) for x, y in zip(a, b, strict=True)]
    with torch.inference_mode():
        together = model(*batched)
        alone = [model(*a), model(*b)]
    assert set(together) == {
        "depth",
        "depth_coarse",
        "confidence",
        "matching_logits_layer2",
        "reference_keys_layer2",
    }
    # Batched convolutions take other kernels: equal up to float32 noise, which these weights
    # amplify (the fixture measures ~3e-5 on depths of a few metres; here depths reach ~40).
    for key, value in together.items():
        for index in range(2):
            torch.testing.assert_close(value[index], alone[index][key][0], rtol=0, atol=1e-3)
    assert (together["depth"][0] - together["depth"][1]).abs().max() > 1e-2


@pytest.mark.parametrize("references", [1, 2, 4, 10])
def test_view_counts(model: torch.nn.Module, references: int) -> None:
    with torch.inference_mode():
        out = model(*random_scene(96, 128, references, seed=references))
    assert out["depth"].shape == (1, 1, 96, 128)
    assert torch.isfinite(out["depth"]).all()


@pytest.mark.parametrize("size", [(96, 128), (256, 320), (480, 640)])
def test_resolutions(model: torch.nn.Module, size: tuple[int, int]) -> None:
    height, width = size
    with torch.inference_mode():
        out = model(*random_scene(height, width, 2))
    assert out["depth"].shape == (1, 1, height, width)
    assert out["depth_coarse"].shape == (1, 1, height // 4, width // 4)
    assert out["confidence"].shape == (1, 1, height, width)
    assert torch.isfinite(out["depth"]).all()
    assert out["confidence"].min() >= 0 and out["confidence"].max() <= 1 + 1e-6


def test_references_matter(model: torch.nn.Module) -> None:
    scene = random_scene(96, 128, 2, seed=3)
    moved = (*scene[:3], scene[3].clone())
    moved[3][..., 0, 3] += 0.1
    with torch.inference_mode():
        change = (model(*scene)["depth"] - model(*moved)["depth"]).abs().max()
    assert change > 1e-3
