"""``mvs2d-convert --checkpoint``: our weights run as another variant with the same tensors."""

from pathlib import Path

import pytest
import torch

from model_export import load_checkpoint
from model_export.checkpoint import read_checkpoint_metadata, save_checkpoint
from model_export.cli import convert_main
from model_export.export import random_inputs

from fixtures import deterministic_model


def test_band_weights_run_on_the_line(tmp_path: Path) -> None:
    """``scannet_robust_band`` weights as ``scannet_robust``: the same tensors, the network of the
    new variant (its answer is that variant's, not the band's), and metadata that says so."""
    band = deterministic_model("scannet_robust_band")
    source = tmp_path / "band.safetensors"
    save_checkpoint(band, source, extra={"weights": "a band run", "training_data": "scenes"})
    out = tmp_path / "line.safetensors"
    args = ["--checkpoint", str(source), "--variant", "scannet_robust", "--out", str(out)]
    assert convert_main(args) == 0
    line = load_checkpoint(out)
    assert line.config.variant == "scannet_robust" and line.config.band_layers == ()
    for name, tensor in band.state_dict().items():
        assert torch.equal(line.state_dict()[name], tensor), name
    inputs = tuple(map(torch.from_numpy, random_inputs(2, 96, 128, seed=3)))
    with torch.inference_mode():
        got = line(*inputs)["depth"]
        expected = deterministic_model("scannet_robust")(*inputs)["depth"]
        with_band = band(*inputs)["depth"]
    assert torch.equal(got, expected)
    assert not torch.allclose(got, with_band)  # the band changes the answer: it is really off
    metadata = read_checkpoint_metadata(out)
    assert metadata["weights"].startswith("a band run; its tensors run as scannet_robust")
    assert metadata["training_data"] == "scenes"


def test_a_variant_with_other_tensors_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "band.safetensors"
    save_checkpoint(deterministic_model("scannet_robust_band"), source)
    out = tmp_path / "x.safetensors"
    for variant in ("scannet", "dtu"):
        args = ["--checkpoint", str(source), "--variant", variant, "--out", str(out)]
        assert convert_main(args) == 2
        assert f"{variant} differs from it in more than its band" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit) as stopped:
        convert_main(
            ["--official-checkpoint", "m.pth", "--variant", "scannet_robust_band", "--out", "x"]
        )
    assert stopped.value.code == 2
    assert "is not a release variant" in capsys.readouterr().err
