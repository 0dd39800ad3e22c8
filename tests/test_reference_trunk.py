"""The slim reference trunk: a trunk file joins only the checkpoint it was distilled for, the
joined network takes its references' keys from it (in PyTorch and in the exported graph), and
``mvs2d-distill`` trains one."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from model_export.checkpoint import (
    CheckpointError,
    file_digest,
    load_checkpoint,
    save_checkpoint,
)
from model_export.config import VARIANTS
from model_export.evaluation import evaluate, network_predictor, synthetic_test_split
from model_export.export import main as export_main
from model_export.export import random_inputs
from model_export.mvs2d import MVS2D
from model_export.reference_trunk import SlimReferenceTrunk
from model_export.training.distill import (
    DistillConfig,
    KeyTargets,
    _batch,
    distillation_pool,
    step_losses,
    total_loss,
    write_trunk,
)
from model_export.training.distill_cli import main as distill_main
from model_export.training.trunk_pruning import pruned_trunk
from mvs2d_contract.onnx_io import load_model, split_graph

from fixtures import deterministic_model

VARIANT = "scannet_robust_band"
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
BUNDLED_CHECKPOINT = CHECKPOINTS / "mvs2d_scannet_synthetic.fp16.safetensors"
SLIM_TRUNK = CHECKPOINTS / "mvs2d_scannet_synthetic.slim_references.fp16.safetensors"


def _trunk_for(model: MVS2D, seed: int) -> SlimReferenceTrunk:
    torch.manual_seed(seed)
    return SlimReferenceTrunk({s: model.attention[s].key_channels for s in model.attention}).eval()


@pytest.fixture(scope="module")
def teacher_and_trunk(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, Path, SlimReferenceTrunk]:
    folder = tmp_path_factory.mktemp("trunk")
    teacher = deterministic_model(VARIANT)
    teacher_path = folder / "teacher.safetensors"
    save_checkpoint(teacher, teacher_path)
    trunk = _trunk_for(teacher, seed=3)
    trunk_path = folder / "trunk.safetensors"
    write_trunk(trunk, teacher_path, DistillConfig(), trunk_path)
    return teacher_path, trunk_path, trunk


def test_the_joined_network_takes_its_keys_from_the_trunk(teacher_and_trunk) -> None:
    teacher_path, trunk_path, trunk = teacher_and_trunk
    joined = load_checkpoint(teacher_path, trunk_path)
    teacher = load_checkpoint(teacher_path)
    assert joined.config.reference_trunk == "slim"
    assert not [name for name in joined.state_dict() if ".key." in name]
    source, references, k, poses = (torch.from_numpy(v) for v in random_inputs(2, 64, 96, seed=1))
    with torch.no_grad():
        keys = joined.reference_keys(references)
        expected = trunk.half().float()(references.flatten(0, 1))  # the file holds fp16
        shared = teacher.reference_keys(references)
        for stage, stage_keys in keys.items():
            assert stage_keys.shape == shared[stage].shape
            assert torch.allclose(stage_keys.flatten(0, 1), expected[stage], atol=1e-5)
        # The source's path is the teacher's: with the teacher's keys it gives the teacher's depth.
        sampling = teacher.sampling(k, poses, (64, 96))
        depth = joined.forward_keyed(source, shared, sampling)["depth"]
        assert torch.equal(depth, teacher.forward_keyed(source, shared, sampling)["depth"])
        assert not torch.allclose(joined(source, references, k, poses)["depth"], depth)


def test_a_trunk_joins_only_the_checkpoint_it_was_distilled_for(
    teacher_and_trunk, tmp_path: Path
) -> None:
    _, trunk_path, _ = teacher_and_trunk
    other = tmp_path / "other.safetensors"
    save_checkpoint(deterministic_model(VARIANT, gain=1.5), other)
    with pytest.raises(CheckpointError, match="was distilled for 'teacher.safetensors'"):
        load_checkpoint(other, trunk_path)
    with pytest.raises(CheckpointError, match="is not a reference trunk file"):
        load_checkpoint(other, other)


def test_a_slim_trunk_needs_attention() -> None:
    with pytest.raises(ValueError, match="no reference trunk"):
        replace(VARIANTS["mono"], reference_trunk="slim")
    with pytest.raises(ValueError, match="reference_trunk must be one of"):
        replace(VARIANTS[VARIANT], reference_trunk="tiny")


def test_the_exported_keys_part_is_the_slim_trunk(teacher_and_trunk, tmp_path: Path) -> None:
    teacher_path, trunk_path, trunk = teacher_and_trunk
    out = tmp_path / "slim.onnx"
    command = ["--checkpoint", str(teacher_path), "--reference-trunk", str(trunk_path)]
    assert export_main([*command, "--out", str(out), "--validation-scenes", "0"]) == 0
    model, metadata = load_model(out)
    assert metadata.weights.endswith("references' keys from the slim trunk trunk.safetensors")
    keys_part = split_graph(model, metadata).keys
    weights = sum(int(np.prod(t.dims)) for t in keys_part.graph.initializer)
    trunk_weights = sum(p.numel() for p in trunk.parameters())
    shared_weights = sum(
        p.numel() for p in load_checkpoint(teacher_path).feature_extractor.parameters()
    )
    # Batch norms fold into the convolutions: about the trunk's weights, a quarter of the shared.
    assert 0.9 * trunk_weights < weights <= trunk_weights < shared_weights / 3
    assert onnx.checker.check_model(keys_part) is None


def test_export_refuses_a_trunk_without_our_checkpoint(teacher_and_trunk, tmp_path: Path) -> None:
    _, trunk_path, _ = teacher_and_trunk
    command = ["--official-checkpoint", "model.pth", "--variant", "scannet"]
    with pytest.raises(SystemExit) as stop:
        export_main([*command, "--reference-trunk", str(trunk_path), "--out", str(tmp_path / "m")])
    assert stop.value.code == 2


def test_distillation_lowers_the_key_loss(tmp_path: Path) -> None:
    """A few phase-1 steps on two tiny scenes: the trained trunk's key loss on them is below a
    fresh one's; the attention phase's KL is finite and a trunk file is written."""
    teacher_path = tmp_path / "teacher.safetensors"
    save_checkpoint(deterministic_model(VARIANT), teacher_path)
    config = DistillConfig(
        scenes=2, height=64, width=96, batch_size=1, key_steps=40, attention_steps=2, warmup_steps=5
    )
    run = tmp_path / "run"
    out = tmp_path / "trunk.safetensors"
    settings = ["--scenes", "2", "--height", "64", "--width", "96", "--batch-size", "1"]
    steps = ["--key-steps", "40", "--attention-steps", "2", "--warmup-steps", "5"]
    files = ["--checkpoint", str(teacher_path), "--out", str(out), "--run-dir", str(run)]
    assert distill_main([*files, *settings, *steps, "--workers", "1"]) == 0
    teacher = load_checkpoint(teacher_path)
    pool = distillation_pool(config, run / "pool", workers=1)
    targets = KeyTargets(teacher, pool)
    trained = load_checkpoint(teacher_path, out).reference_trunk
    fresh = _trunk_for(teacher, seed=0)
    batch = _batch(pool, torch.tensor([0, 1]), torch.Generator().manual_seed(0))
    with torch.no_grad():
        losses = {
            name: total_loss(step_losses(targets, trunk, batch, False), config).item()
            for name, trunk in (("trained", trained), ("fresh", fresh))
        }
        attention = step_losses(targets, trained, batch, True)
    assert losses["trained"] < 0.5 * losses["fresh"]
    assert all(torch.isfinite(v) for v in attention.values()) and "kl_layer2" in attention
    # Resuming with other settings is refused, naming them.
    assert distill_main([*files, *settings, *steps, "--resume", "--seed", "1"]) == 2


def test_a_run_goes_on_from_a_trunk_file_and_records_it(
    teacher_and_trunk, tmp_path: Path, capsys
) -> None:
    """``--init-trunk``: the student starts from the file's tensors (with no steps it writes them
    back), the written trunk records the one it started from (nested, over two runs), and a
    trunk distilled for another checkpoint, or a resume from another start, is refused."""
    teacher_path, trunk_path, _ = teacher_and_trunk
    tiny = ["--scenes", "2", "--height", "64", "--width", "96", "--batch-size", "1"]
    no_steps = ["--key-steps", "0", "--attention-steps", "0", "--workers", "1"]

    def run(teacher: Path, init: Path, name: str, *extra: str) -> tuple[int, Path]:
        out = tmp_path / f"{name}.safetensors"
        files = ["--checkpoint", str(teacher), "--out", str(out), "--run-dir", str(tmp_path / name)]
        return distill_main([*files, "--init-trunk", str(init), *tiny, *no_steps, *extra]), out

    code, second = run(teacher_path, trunk_path, "second")
    assert code == 0
    started, written = load_file(trunk_path), load_file(second)
    assert started.keys() == written.keys()
    assert all(torch.equal(started[name], written[name]) for name in started)
    code, third = run(teacher_path, second, "third")
    assert code == 0
    with safe_open(str(third), framework="pt") as f:
        record = json.loads(f.metadata()["init_trunk"])
    assert record["file"] == "second.safetensors" and record["sha256"] == file_digest(second)
    assert record["distillation"]["scenes"] == 2
    assert record["init_trunk"]["sha256"] == file_digest(trunk_path)
    assert record["init_trunk"]["distillation"]["scenes"] == DistillConfig().scenes
    assert "init_trunk" not in record["init_trunk"]

    assert run(teacher_path, trunk_path, "third", "--resume")[0] == 2
    assert "holds other settings" in capsys.readouterr().err
    other = tmp_path / "other.safetensors"
    save_checkpoint(deterministic_model(VARIANT, gain=1.5), other)
    assert run(other, trunk_path, "other")[0] == 2
    assert "was distilled for 'teacher.safetensors'" in capsys.readouterr().err


def test_distill_refuses_bad_settings(tmp_path: Path, capsys) -> None:
    files = ["--checkpoint", str(tmp_path / "t"), "--out", str(tmp_path / "o"), "--run-dir", "r"]
    assert distill_main([*files, "--height", "100"]) == 2
    assert "multiples of 32, got 100x320" in capsys.readouterr().err
    assert distill_main([*files, "--batch-size", "0"]) == 2
    assert "batch_size=0" in capsys.readouterr().err


def test_the_committed_slim_trunk_stands_in_for_the_bundled_references() -> None:
    """The committed trunk joins the committed checkpoint it was distilled for, and its depth on
    rendered test scenes is about the teacher's; the same network with an undistilled trunk is
    far off (what the distillation bought)."""
    teacher = load_checkpoint(BUNDLED_CHECKPOINT)
    slim = load_checkpoint(BUNDLED_CHECKPOINT, SLIM_TRUNK)
    undistilled = load_checkpoint(BUNDLED_CHECKPOINT, SLIM_TRUNK)
    undistilled.reference_trunk.load_state_dict(_trunk_for(teacher, seed=0).state_dict())
    size = teacher.config.training_resolution
    depth_range = (teacher.config.min_depth, teacher.config.max_depth)
    abs_rel = {
        name: evaluate(network_predictor(model), synthetic_test_split(4, size), size, depth_range)[
            "abs_rel"
        ]
        for name, model in (("teacher", teacher), ("slim", slim), ("undistilled", undistilled))
    }
    assert abs_rel["slim"] < 1.1 * abs_rel["teacher"], abs_rel
    assert abs_rel["undistilled"] > 1.5 * abs_rel["teacher"], abs_rel


def _silence_all_but(teacher: MVS2D, generator: torch.Generator) -> None:
    """Give ``teacher``'s trunk random running statistics and make exactly half of each channel
    group dead (zero batch-norm scale and shift): its stream channels in every stage, and every
    block's inner channels. What stays alive is drawn with ``generator``."""
    extractor = teacher.feature_extractor

    def silence(norm: torch.nn.BatchNorm2d, dead: torch.Tensor) -> None:
        norm.running_mean.copy_(torch.randn(norm.num_features, generator=generator))
        norm.running_var.copy_(torch.rand(norm.num_features, generator=generator) + 0.5)
        norm.weight[dead] = 0
        norm.bias[dead] = 0

    def half(count: int) -> torch.Tensor:
        return torch.randperm(count, generator=generator)[: count // 2]

    with torch.no_grad():
        dead = half(extractor.channels["stem"])
        silence(extractor.bn1, dead)
        for name in extractor.stages:
            if name != "layer1":
                dead = half(extractor.channels[name])
            for block in getattr(extractor, name):
                silence(block.bn1, half(block.bn1.num_features))
                silence(block.bn2, dead)
                if block.downsample is not None:
                    silence(block.downsample[1], dead)


def test_a_teacher_start_keeps_the_teachers_live_channels() -> None:
    """``start = "teacher"``: for a teacher whose trunk has exactly half of each channel group
    dead, the pruned student keeps the live half and gives the teacher's own keys."""
    teacher = deterministic_model(VARIANT).float().eval()
    _silence_all_but(teacher, torch.Generator().manual_seed(3))
    images = torch.rand(4, 3, 64, 96, generator=torch.Generator().manual_seed(4))
    keys = {s: teacher.attention[s].key for s in teacher.attention}
    student = pruned_trunk(teacher.feature_extractor, keys, images).eval()
    with torch.no_grad():
        expected = teacher.reference_keys(images[None])
        got = student(images)
    assert set(got) == set(expected) == set(teacher.attention)
    for stage, key in got.items():
        target = expected[stage][0]
        assert torch.allclose(key, target, atol=1e-5 * target.abs().max()), stage


def test_a_teacher_start_and_an_init_trunk_exclude_each_other(
    teacher_and_trunk, tmp_path: Path, capsys
) -> None:
    teacher_path, trunk_path, _ = teacher_and_trunk
    run = tmp_path / "run"
    files = ["--checkpoint", str(teacher_path), "--out", str(tmp_path / "o"), "--run-dir", str(run)]
    assert distill_main([*files, "--init-trunk", str(trunk_path), "--start", "teacher"]) == 2
    assert "exclude each other" in capsys.readouterr().err and not run.exists()
    assert distill_main([*files, "--start", "pruned"]) == 2
    assert "start must be one of ('random', 'teacher'), got 'pruned'" in capsys.readouterr().err
