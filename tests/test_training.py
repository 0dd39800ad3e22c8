"""Training lowers the loss, and a resumed run is the same run."""

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from model_export.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from model_export.training.datasets import render_pool
from model_export.training.loop import FINAL_MODEL, snapshot, train
from model_export.training.precision import cpu_has_bf16_matmul, resolve_precision
from model_export.training.settings import TrainConfig, load_train_config

TINY = dict(
    steps=4,
    batch_size=1,
    height=64,
    width=64,
    views=2,
    precision="fp32",
    num_workers=0,
    log_every=1,
    validate_every=1000,
    checkpoint_every=1,
    validation_samples=1,
)


V2_SETTINGS = {
    "lr_schedule": "cosine",
    "warmup_steps": 1,
    "pose_noise_degrees": 2.0,
    "pose_noise_metres": 0.05,
    "framings": "64x64, 64x64@128x128",
    "depth_loss": "relative",
}
"""Weights v2's training: schedule, pose noise, windows of larger frames and the relative loss."""


@pytest.mark.parametrize("schedule", [{}, V2_SETTINGS], ids=["v1", "v2-settings"])
def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path: Path, schedule: dict) -> None:
    settings = dict(TINY, **schedule)
    straight = train(TrainConfig(**settings, out_dir=str(tmp_path / "a")))
    stopped = train(TrainConfig(**settings, out_dir=str(tmp_path / "b")), stop_at=2)
    assert stopped.name == "last.pt" and not (tmp_path / "b" / FINAL_MODEL).exists()
    resumed = train(TrainConfig(**settings, out_dir=str(tmp_path / "b")), resume=True)
    a, b = load_file(str(straight)), load_file(str(resumed))
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    # the run state can be written out as our fp16 checkpoint (how the bundled model is made)
    step = snapshot(tmp_path / "b", tmp_path / "snapshot.safetensors")
    snap = load_file(str(tmp_path / "snapshot.safetensors"))
    assert step == 4 and snap["refine.out.weight"].dtype == torch.float16
    torch.testing.assert_close(
        snap["refine.out.weight"].float(), b["refine.out.weight"], atol=1e-3, rtol=1e-3
    )
    log = (tmp_path / "b" / "log.jsonl").read_text().splitlines()
    assert [line.count('"step": 3') for line in log].count(1) == 1
    # the weights say how they were trained: framings, pose noise and schedule
    recipe = (
        "(framings 64x64, 64x64@128x128; reference poses perturbed by up to 2 deg and 5 cm; "
        "relative depth loss; lr 0.0002 cosine)"
        if schedule
        else "(64x64 frames; lr 0.0002 constant)"
    )
    weights = read_checkpoint_metadata(tmp_path / "snapshot.safetensors")["weights"]
    assert (
        weights
        == f"mvs2d-train from scratch, 4 steps of batch 1 on fresh synthetic scenes {recipe}"
    )


def test_training_lowers_the_loss_on_a_fixed_batch(tmp_path: Path) -> None:
    from model_export.config import get_config
    from model_export.data.synthetic import render_sample
    from model_export.inputs import network_inputs
    from model_export.mvs2d import MVS2D
    from model_export.training.objective import depth_loss

    torch.manual_seed(0)
    model = MVS2D(get_config("scannet")).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4)
    sample = render_sample(5, views=2, size=(64, 64))
    inputs = network_inputs(
        sample["images"][None], sample["intrinsics"][None], sample["world_to_camera"][None]
    )
    target = sample["depths"][None, :1]
    losses = []
    for _ in range(12):
        loss = depth_loss(model(*inputs), target, model)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], json.dumps(losses)


def test_the_relative_loss_is_the_error_abs_rel_averages() -> None:
    """Near and far pixels off by the same fraction weigh the same in ``relative``; in ``l1``
    the far one weighs its depth's worth more; pixels without ground truth weigh nothing."""
    from model_export.config import get_config
    from model_export.mvs2d import MVS2D
    from model_export.training.objective import depth_loss

    model = MVS2D(get_config("scannet"))
    target = torch.tensor([1.0, 5.0, 0.0]).reshape(1, 1, 1, 3)
    outputs = {"depth": torch.tensor([1.1, 5.5, 3.0]).reshape(1, 1, 1, 3)}
    assert depth_loss(outputs, target, model).item() == pytest.approx((0.1 + 0.5) / 2)
    assert depth_loss(outputs, target, model, "relative").item() == pytest.approx(0.1)


def test_config_file_and_flags(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text("steps = 7\nheight = 96\n")
    config = load_train_config(path, {"height": 128, "width": None})
    assert (config.steps, config.height, config.width) == (7, 128, 256)
    path.write_text("stepz = 7\n")
    try:
        load_train_config(path, {})
    except ValueError as err:
        assert "unknown settings ['stepz']" in str(err)
    else:
        raise AssertionError("a misspelt setting was accepted")
    path.write_text('compile = "yes"\n')
    with pytest.raises(ValueError, match="compile must be true or false, got 'yes'"):
        load_train_config(path, {})


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--batch-size", "0"], "batch_size must be a whole number >= 1, got 0"),
        (["--views", "1"], "views must be a whole number >= 2, got 1"),
        (["--validate-every", "0"], "validate_every must be a whole number >= 1, got 0"),
        (["--learning-rate", "nan"], "learning_rate must be finite and > 0, got nan"),
        (["--min-lr-ratio", "1.5"], "min_lr_ratio must be in [0, 1], got 1.5"),
        (["--height", "100"], "height 100 must be a multiple of 32 in [64, 2048]"),
        (["--precision", "fp8"], "precision must be one of ('fp32', 'bf16', 'auto'), got 'fp8'"),
        (["--depth-loss", "l2"], "depth_loss must be one of ('l1', 'relative'), got 'l2'"),
        (
            ["--variant", "dtu", "--depth-loss", "relative"],
            "depth_loss 'relative' does not go with dtu's confidence head",
        ),
        (["--variant", "nope"], "unknown variant 'nope'"),
        (["--config", "missing.toml"], "No such file or directory: 'missing.toml'"),
        (["--stop-at", "-1"], "argument --stop-at: expected a whole number >= 1, got '-1'"),
        (["--render-pool", "0"], "argument --render-pool: expected a whole number >= 1, got '0'"),
        (["--render-pool", "2"], "--render-pool: rendering a pool needs scene_pool > 0"),
    ],
)
def test_settings_that_cannot_train_are_usage_errors(
    flags: list[str], message: str, capsys
) -> None:
    """Exit 2 with the setting named, before any scene is rendered (each was a traceback, some
    only after the first step or at the first validation)."""
    from model_export.training.cli import main

    with pytest.raises(SystemExit) as stopped:
        main([*flags, "--out-dir", "never-made"])
    assert stopped.value.code == 2
    assert message in capsys.readouterr().err
    assert not Path("never-made").exists()


def test_a_missing_init_checkpoint_is_named(tmp_path: Path, capsys) -> None:
    from model_export.training.cli import main

    for flag in ("--init-checkpoint", "--init-official"):
        missing = str(tmp_path / "missing.pt")
        assert main([flag, missing, "--steps", "1", "--out-dir", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("mvs2d-train: ") and missing in err and "Traceback" not in err


def test_a_whole_number_setting_in_a_file_must_be_one(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text("steps = 1000.0\n")
    with pytest.raises(ValueError, match="steps must be a whole number, got 1000.0"):
        load_train_config(path, {})
    path.write_text("learning_rate = [1]\n")
    with pytest.raises(ValueError, match=r"learning_rate must be a number, got \[1\]"):
        load_train_config(path, {})
    path.write_text("steps = [\n")
    with pytest.raises(ValueError, match=f"{path}: not TOML"):
        load_train_config(path, {})


def test_a_boolean_flag_reads_true_and_false(capsys) -> None:
    from model_export.training.cli import main

    with pytest.raises(SystemExit):  # refused before any work
        main(["--compile", "maybe", "--steps", "0"])
    assert "expected true or false, got 'maybe'" in capsys.readouterr().err


def test_auto_precision_is_bf16_exactly_where_the_cpu_multiplies_bf16(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    for flags, expected in [
        ("fpu avx2 avx512f avx512_vnni", False),
        ("fpu avx512f avx512_bf16", True),  # AMD EPYC (Zen 4)
        ("fpu avx512f amx_tile amx_bf16", True),  # Intel Sapphire Rapids
    ]:
        cpuinfo.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
        assert cpu_has_bf16_matmul(cpuinfo) is expected, flags
    assert cpu_has_bf16_matmul(tmp_path / "absent") is False
    cpu = torch.device("cpu")
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16\n")
    assert resolve_precision("auto", cpu, cpuinfo) == torch.bfloat16
    assert resolve_precision("fp32", cpu, cpuinfo) is None
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu avx2\n")
    assert resolve_precision("auto", cpu, cpuinfo) is None
    assert resolve_precision("bf16", cpu, cpuinfo) == torch.bfloat16
    assert resolve_precision("auto", torch.device("cuda"), cpuinfo) == torch.bfloat16
    with pytest.raises(ValueError, match="fp32, bf16 or auto"):
        resolve_precision("fp16", cpu, cpuinfo)


def test_a_rendered_pool_is_what_training_reads(tmp_path: Path) -> None:
    config = TrainConfig(
        **dict(TINY, steps=3, batch_size=2, validation_samples=2, validate_every=3),
        scene_pool=2,
        sample_cache=str(tmp_path / "cache"),
        out_dir=str(tmp_path / "run"),
    )
    assert render_pool(config, workers=1) == 2 + 2  # pool and validation samples
    assert render_pool(config, workers=1) == 0
    files = sorted(p.name for p in (tmp_path / "cache").rglob("*.pt"))
    assert files == ["0.pt", "1.pt", "900000000.pt", "900000001.pt"]
    final = train(config)
    assert sorted(p.name for p in (tmp_path / "cache").rglob("*.pt")) == files
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert log[0] == {"step": 0, "start": {"device": "cpu", "precision": "fp32", "compile": False}}
    assert log[-1]["step"] == 3 and "validation" in log[-1]
    weights = read_checkpoint_metadata(final)["weights"]
    assert weights == (
        "mvs2d-train from scratch, 3 steps of batch 2 on a pool of 2 synthetic scenes"
        " (64x64 frames; lr 0.0002 constant)"
    )
    with pytest.raises(ValueError, match="needs scene_pool > 0 and a sample_cache"):
        render_pool(TrainConfig(**TINY, sample_cache=str(tmp_path / "cache")), workers=1)


def test_a_fine_tuned_checkpoint_says_what_it_started_from(tmp_path: Path) -> None:
    first = train(TrainConfig(**dict(TINY, steps=1), out_dir=str(tmp_path / "a")))
    tuned = TrainConfig(
        **dict(TINY, steps=2), init_checkpoint=str(first), out_dir=str(tmp_path / "b")
    )
    train(tuned)
    # the start is recorded when the run starts: replacing the initial file changes nothing
    save_checkpoint(load_checkpoint(first), first, extra={"weights": "something else"})
    snapshot(tmp_path / "b", tmp_path / "tuned.safetensors")
    assert read_checkpoint_metadata(tmp_path / "tuned.safetensors")["weights"] == (
        "mvs2d-train from scratch, 1 steps of batch 1 on fresh synthetic scenes (64x64 frames; lr 0.0002 constant); "
        "then mvs2d-train 2 steps of batch 1 on fresh synthetic scenes (64x64 frames; lr 0.0002 constant)"
    )
    # a checkpoint of another variant is refused, not trained under the config's name
    other = TrainConfig(
        **TINY, variant="mono", init_checkpoint=str(first), out_dir=str(tmp_path / "c")
    )
    with pytest.raises(
        ValueError, match="holds variant 'scannet', but the run's variant is 'mono'"
    ):
        train(other)


def test_a_larger_variant_starts_from_the_tensors_it_shares(tmp_path: Path) -> None:
    from model_export.checkpoint import CheckpointError
    from model_export.training.loop import build_initial_model

    small = train(TrainConfig(**dict(TINY, steps=1), out_dir=str(tmp_path / "a")))
    robust = TrainConfig(
        **dict(TINY, steps=1, variant="scannet_robust", seed=5),
        init_checkpoint=str(small),
        init_partial=True,
        out_dir=str(tmp_path / "b"),
    )
    started = build_initial_model(robust).state_dict()
    shared = load_checkpoint(small).state_dict()
    assert all(torch.equal(started[name], tensor) for name, tensor in shared.items())
    fresh = sorted(set(started) - set(shared))
    assert "feature_extractor.layer3.0.conv1.weight" in fresh
    # the tensors only the larger variant has are the seeded init, not zeros or copies
    seeded = build_initial_model(replace(robust, init_checkpoint="", init_partial=False))
    assert all(torch.equal(started[name], seeded.state_dict()[name]) for name in fresh)
    train(robust)
    snapshot(tmp_path / "b", tmp_path / "robust.safetensors")
    assert load_checkpoint(tmp_path / "robust.safetensors").config.variant == "scannet_robust"
    assert read_checkpoint_metadata(tmp_path / "robust.safetensors")["weights"] == (
        "mvs2d-train from scratch, 1 steps of batch 1 on fresh synthetic scenes (64x64 frames; "
        "lr 0.0002 constant), its tensors in a scannet_robust network (the rest fresh); then "
        "mvs2d-train 1 steps of batch 1 on fresh synthetic scenes (64x64 frames; lr 0.0002 constant)"
    )
    # the other way round the checkpoint has tensors the network lacks: refused, named
    shrink = replace(
        robust, variant="scannet", init_checkpoint=str(tmp_path / "robust.safetensors")
    )
    with pytest.raises(CheckpointError, match=r"unexpected: 82 \(attention.layer3"):
        build_initial_model(shrink)
    with pytest.raises(ValueError, match="init_partial needs an init_checkpoint"):
        TrainConfig(init_partial=True)


def test_the_cosine_schedule_warms_up_and_decays() -> None:
    from model_export.training.settings import learning_rate_at

    config = TrainConfig(
        steps=100, learning_rate=1e-3, lr_schedule="cosine", warmup_steps=10, min_lr_ratio=0.1
    )
    rates = [learning_rate_at(config, step) for step in range(100)]
    assert rates[0] == pytest.approx(1e-4) and rates[9] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(rates[9:], rates[10:], strict=False))
    assert rates[55] == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    assert learning_rate_at(config, 100) == pytest.approx(1e-4)
    assert learning_rate_at(TrainConfig(learning_rate=3e-4), 5000) == 3e-4
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        TrainConfig(lr_schedule="step")


def test_pose_augmentation_keeps_the_source_and_is_seeded() -> None:
    from model_export.training.objective import pose_augment

    poses = torch.eye(4, dtype=torch.float64).repeat(2, 3, 1, 1)
    poses[:, 1:, 0, 3] = 0.2
    noisy = pose_augment(poses, 1.0, 0.02, seed=7)
    assert torch.equal(noisy[:, 0], poses[:, 0]) and not torch.equal(noisy[:, 1:], poses[:, 1:])
    assert torch.equal(noisy, pose_augment(poses, 1.0, 0.02, seed=7))
    assert pose_augment(poses, 0.0, 0.0, seed=7) is poses


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "configs").glob("*.toml")))
def test_shipped_configs_load(path: Path) -> None:
    """Every committed run configuration parses (settings known, framings well formed), and its
    init checkpoint is committed, or made in runs/ by a command its comments give, or is the
    final model of another committed configuration that its comments name."""
    config = load_train_config(path, {})
    assert config.steps > 0 and Path(config.out_dir).parts[0] == "runs"
    start = config.init_checkpoint
    text = path.read_text()
    if start.startswith("runs/"):
        made_by = [
            other
            for other in path.parent.glob("*.toml")
            if Path(start) == Path(load_train_config(other, {}).out_dir) / FINAL_MODEL
        ]
        assert (
            f"> {start}" in text
            or f"--snapshot {start}" in text
            or f"--out {start}" in text
            or any(f"configs/{other.name}" in text for other in made_by)
        )
    elif start:
        assert (Path(__file__).parents[1] / start).is_file()
