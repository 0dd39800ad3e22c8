"""The original release's checkpoints map entry for entry onto our network."""

import pytest
import torch

from model_export import MVS2D, config, get_config, load_official_checkpoint
from model_export.official import convert_official_state_dict, official_module_keys

from fixtures import deterministic_official_state_dict, layouts, needs_shared

pytestmark = needs_shared

VARIANTS = sorted(config.RELEASE_VARIANTS)
"""The release's; the fixture's layouts must be exactly these (checked below)."""


def test_the_fixture_has_a_layout_for_each_of_our_variants() -> None:
    assert sorted(name for name in layouts() if not name.startswith("_")) == VARIANTS


@pytest.mark.parametrize("variant", VARIANTS)
def test_layout_maps_entry_for_entry(variant: str) -> None:
    layout = layouts()[variant]
    official = {name: shape for name, shape, *_ in layout["state_dict"]}
    assert len(official) == layout["num_state_dict_entries"]
    state = {name: torch.zeros(shape) for name, shape in official.items()}
    converted, unknown = convert_official_state_dict(state, get_config(variant))
    assert unknown == []
    ours = MVS2D(get_config(variant)).state_dict()
    dropped = set(layout["unused_parameters"])
    assert len(converted) == len(official) - len(dropped)
    assert set(converted) == set(ours)
    for name, tensor in converted.items():
        assert tuple(tensor.shape) == tuple(ours[name].shape), name
    assert not any(name.startswith("temp.") for name in ours)


@pytest.mark.parametrize("variant", VARIANTS)
def test_positional_order_matches_the_release(variant: str) -> None:
    expected = layouts()[variant]["temp_index_to_layers_key"]
    keys = official_module_keys(get_config(variant))
    assert {f"temp.{i}": list(key) for i, key in enumerate(keys)} == expected


@pytest.mark.parametrize("variant", VARIANTS)
def test_deterministic_weights_load_strictly(variant: str) -> None:
    layout = layouts()[variant]
    model = load_official_checkpoint(deterministic_official_state_dict(variant), variant)
    assert not model.training
    trainable = sum(p.numel() for p in model.parameters())
    unused = sum(
        torch.Size(shape).numel()
        for name, shape, *_ in layout["state_dict"]
        if name in layout["unused_parameters"]
    )
    assert trainable == layout["trainable_params"] - unused
    official = deterministic_official_state_dict(variant)
    assert torch.equal(model.refine.conv1.weight, official["conv_up.0.weight"])
    assert torch.equal(
        model.depth_encoder.layer4[1].bn2.running_var,
        official["base_model2.layer4.1.bn2.running_var"],
    )
