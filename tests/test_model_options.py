"""Depth-code ablations, confidence outputs and our own safetensors checkpoints."""

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from model_export import (
    DEPTH_CODES,
    CheckpointError,
    build_model,
    load_checkpoint,
)
from model_export.checkpoint import read_checkpoint_metadata, save_checkpoint

from fixtures import deterministic_model
from scenes import random_scene


def test_depth_codes() -> None:
    codes = {
        kind: build_model("scannet", depth_code=kind).attention["layer2"].depth_code
        for kind in DEPTH_CODES
    }
    assert isinstance(codes["learned"].weight, torch.nn.Parameter)
    uniform = codes["uniform"].weight
    assert torch.equal(uniform, uniform[:1].expand_as(uniform))
    linear = codes["linear"].weight
    torch.testing.assert_close(linear[5], 5 * linear[1])
    cosine = codes["cosine"].weight
    assert torch.equal(cosine[0, 0::2], torch.zeros(16)) and torch.equal(
        cosine[0, 1::2], torch.ones(16)
    )
    # non-learned codes are fixed buffers, reproducible and stored in checkpoints
    again = build_model("scannet", depth_code="linear").attention["layer2"].depth_code.weight
    assert torch.equal(again, linear)
    assert (
        "attention.layer2.depth_code.weight"
        in build_model("scannet", depth_code="cosine").state_dict()
    )


def test_unknown_options_are_refused() -> None:
    with pytest.raises(ValueError, match="depth_code must be one of"):
        build_model("scannet", depth_code="random")
    with pytest.raises(ValueError, match="unknown variant 'kitti'"):
        build_model("kitti")


def test_uncertainty_only_with_the_head() -> None:
    scene = random_scene(64, 96, 2)
    with torch.inference_mode():
        plain = build_model("scannet").eval()(*scene)
        dtu = build_model("dtu").eval()(*scene)
    assert "uncertainty" not in plain
    assert dtu["uncertainty"].shape == (1, 1, 64, 96) and (dtu["uncertainty"] > 0).all()


def test_confidence_is_high_for_a_peaked_distribution() -> None:
    model = build_model("scannet").eval()
    peaked = torch.full((1, 512, 2, 2), -30.0)
    peaked[:, 100] = 10.0
    flat = torch.zeros(1, 512, 2, 2)
    one = torch.ones(1, 1, 2, 2)
    assert model._confidence(peaked.softmax(1), one).min() > 0.99
    assert model._confidence(flat.softmax(1), one).max() < 33 / 512 + 1e-6


def test_our_checkpoint_round_trip(tmp_path: Path) -> None:
    model = deterministic_model("dtu")
    scene = random_scene(64, 64, 4)
    scene[3][..., :3, 3] *= 1000  # DTU works in millimetres
    save_checkpoint(model, tmp_path / "fp32.safetensors")
    save_checkpoint(
        model, tmp_path / "fp16.safetensors", dtype=torch.float16, extra={"weights": "test"}
    )
    assert read_checkpoint_metadata(tmp_path / "fp16.safetensors")["weights"] == "test"
    exact = load_checkpoint(tmp_path / "fp32.safetensors")
    half = load_checkpoint(tmp_path / "fp16.safetensors")
    assert exact.config == model.config and not half.training
    with torch.inference_mode():
        reference, same = model(*scene)["depth"], exact(*scene)["depth"]
        assert torch.equal(reference, same)
        assert half(*scene)["depth"].dtype == torch.float32
    assert (tmp_path / "fp16.safetensors").stat().st_size < 0.6 * (
        tmp_path / "fp32.safetensors"
    ).stat().st_size


def test_foreign_safetensors_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(path))
    with pytest.raises(CheckpointError, match="not an mvs2d checkpoint"):
        load_checkpoint(path)
    path.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)
