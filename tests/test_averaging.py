"""``mvs2d-average``: two checkpoints of one network averaged tensor by tensor."""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from model_export import load_checkpoint
from model_export.averaging import main as average_main
from model_export.checkpoint import read_checkpoint_metadata, save_checkpoint

from fixtures import deterministic_model

START = "mvs2d-train 100 steps"
LEG = START + "; then mvs2d-train 50 steps (relative depth loss)"


def _pair(tmp_path: Path) -> tuple[Path, Path]:
    """A start and a leg that continued it (its tensors scaled and its BN statistics moved)."""
    start = deterministic_model("scannet")
    leg = deterministic_model("scannet", gain=1.7)
    first, second = tmp_path / "start.safetensors", tmp_path / "leg.safetensors"
    save_checkpoint(start, first, extra={"weights": START, "training_data": "rooms"})
    save_checkpoint(leg, second, extra={"weights": LEG, "training_data": "rooms"})
    return first, second


def test_the_average_is_the_weighted_sum_of_every_floating_tensor(tmp_path: Path) -> None:
    first, second = _pair(tmp_path)
    out = tmp_path / "soup.safetensors"
    assert average_main([str(first), str(second), "--weight", "0.25", "--out", str(out)]) == 0
    a, b, soup = (load_checkpoint(p).state_dict() for p in (first, second, out))
    moved = 0
    for name, tensor in soup.items():
        if tensor.is_floating_point():
            torch.testing.assert_close(tensor, 0.25 * a[name] + 0.75 * b[name], msg=name)
            moved += int(not torch.equal(a[name], b[name]))
        else:
            assert torch.equal(tensor, a[name]), name
    assert moved > 10 and any("running_var" in name for name in soup)
    metadata = read_checkpoint_metadata(out)
    assert metadata["weights"] == (
        f"{START}; then (mvs2d-average) 0.25 of these tensors and 0.75 of the same continued by: "
        "mvs2d-train 50 steps (relative depth loss)"
    )
    assert metadata["training_data"] == "rooms"


def test_unrelated_runs_name_both_histories(tmp_path: Path) -> None:
    first, second = _pair(tmp_path)
    save_checkpoint(load_checkpoint(second), second, extra={"weights": "another run"})
    out = tmp_path / "soup.safetensors"
    assert average_main([str(first), str(second), "--out", str(out), "--fp16"]) == 0
    assert read_checkpoint_metadata(out)["weights"] == (
        f"(mvs2d-average) 0.5 of [{START}] and 0.5 of [another run]"
    )
    stored = load_file(str(out))
    assert {t.dtype for t in stored.values() if t.is_floating_point()} == {torch.float16}


def test_other_networks_and_weights_outside_the_open_interval_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    first, _ = _pair(tmp_path)
    robust = tmp_path / "robust.safetensors"
    save_checkpoint(deterministic_model("scannet_robust"), robust)
    out = tmp_path / "soup.safetensors"
    assert average_main([str(first), str(robust), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "are not the same network" in err and "variant 'scannet' vs 'scannet_robust'" in err
    for weight in ("0", "1", "1.5"):
        assert average_main([str(first), str(first), "--weight", weight, "--out", str(out)]) == 2
        assert "weight must lie strictly between 0 and 1" in capsys.readouterr().err
    assert not out.exists()
