"""Checkpoints that are not what they claim are refused with a message that says why."""

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from model_export import CheckpointError, load_official_checkpoint

from fixtures import deterministic_official_state_dict, needs_shared

pytestmark = needs_shared


@pytest.fixture(scope="module")
def good_state() -> dict[str, torch.Tensor]:
    return deterministic_official_state_dict("scannet")


@pytest.fixture
def saved(tmp_path: Path, good_state: dict[str, torch.Tensor]) -> Path:
    path = tmp_path / "model.pth"
    torch.save(good_state, path)
    return path


def test_a_good_file_loads(saved: Path) -> None:
    assert load_official_checkpoint(saved, "scannet").config.variant == "scannet"


def test_a_variant_the_release_does_not_have_is_refused(saved: Path) -> None:
    with pytest.raises(CheckpointError, match="'scannet_robust_band' is not one of the original"):
        load_official_checkpoint(saved, "scannet_robust_band")


def test_a_data_parallel_prefix_is_unwrapped(tmp_path: Path, good_state: dict) -> None:
    path = tmp_path / "dp.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in good_state.items()}}, path)
    unwrapped = load_official_checkpoint(path, "scannet").state_dict()
    direct = load_official_checkpoint(good_state, "scannet").state_dict()
    assert unwrapped.keys() == direct.keys()
    assert all(torch.equal(unwrapped[name], direct[name]) for name in direct)


def test_truncated_file(saved: Path) -> None:
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_official_checkpoint(saved, "scannet")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        load_official_checkpoint(tmp_path / "nope.pth", "scannet")


def test_missing_key(good_state: dict) -> None:
    state = dict(good_state)
    del state["temp.2.weight"]
    with pytest.raises(CheckpointError, match=r"missing: 1 \(attention\.layer2\.key\.weight\)"):
        load_official_checkpoint(state, "scannet")


def test_unexpected_key(good_state: dict) -> None:
    state = dict(good_state, **{"extra_head.weight": torch.zeros(3)})
    with pytest.raises(CheckpointError, match=r"unexpected: 1 \(<official>extra_head\.weight\)"):
        load_official_checkpoint(state, "scannet")


def test_wrong_shape(good_state: dict) -> None:
    state = dict(good_state, **{"depth_regressor.3.weight": torch.zeros(512, 512, 3, 3)})
    with pytest.raises(
        CheckpointError, match=r"wrong shape: 1 \(depth_regressor\.logits\.weight \(checkpoint"
    ):
        load_official_checkpoint(state, "scannet")


def test_another_variants_checkpoint(good_state: dict) -> None:
    with pytest.raises(CheckpointError, match="another variant"):
        load_official_checkpoint(good_state, "demon")
    with pytest.raises(CheckpointError, match="missing"):
        load_official_checkpoint(good_state, "scannet_robust")


def test_a_pickle_that_is_not_a_state_dict(tmp_path: Path) -> None:
    path = tmp_path / "list.pth"
    torch.save([torch.zeros(2), "hello"], path)
    with pytest.raises(CheckpointError, match="not a state dict"):
        load_official_checkpoint(path, "scannet")
    path = tmp_path / "mixed.pth"
    torch.save({"epoch": 3, "weights": torch.zeros(2)}, path)
    with pytest.raises(CheckpointError, match="entries that are not tensors"):
        load_official_checkpoint(path, "scannet")


def test_a_pickle_with_code_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "code.pth"
    torch.save({"weights": torch.nn.Linear(2, 2)}, path)  # a module object needs full unpickling
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_official_checkpoint(path, "scannet")


def test_convert_command(saved: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from model_export import load_checkpoint
    from model_export.cli import convert_main

    out = tmp_path / "ours.safetensors"
    args = ["--official-checkpoint", str(saved), "--variant", "scannet", "--out", str(out)]
    assert convert_main(args) == 0
    assert load_checkpoint(out).config.variant == "scannet"
    saved.write_bytes(b"not a checkpoint")
    assert convert_main(args) == 2
    assert "cannot read checkpoint" in capsys.readouterr().err


def _mains() -> dict[str, Callable[[list[str]], int]]:
    from model_export.averaging import main as average_main
    from model_export.cli import convert_main
    from model_export.export import main as export_main
    from model_export.training.cli import main as train_main

    return {
        "mvs2d-export": export_main,
        "mvs2d-convert": convert_main,
        "mvs2d-train": train_main,
        "mvs2d-average": average_main,
    }


@pytest.mark.parametrize(
    ("command", "args", "option"),
    [
        ("mvs2d-export", ["--checkpoint", "any.safetensors"], "--out"),
        ("mvs2d-export", ["--checkpoint", "any.safetensors", "--out", "m.onnx"], "--int8"),
        ("mvs2d-convert", ["--checkpoint", "any.safetensors", "--variant", "scannet"], "--out"),
        ("mvs2d-train", [], "--snapshot"),
        ("mvs2d-average", [__file__, __file__], "--out"),  # inputs must exist: any file does
    ],
)
def test_an_output_in_a_missing_folder_is_refused_before_any_work(
    command: str, args: list[str], option: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each command would have loaded, exported or trained first and failed on the write."""
    with pytest.raises(SystemExit) as stopped:
        _mains()[command]([*args, option, str(tmp_path / "missing" / "out.file")])
    assert stopped.value.code == 2
    assert f"{option}: the folder {tmp_path / 'missing'} does not exist" in capsys.readouterr().err
