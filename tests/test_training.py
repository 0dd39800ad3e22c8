"""Training lowers the loss, and a resumed run is the same run."""

from pathlib import Path

import torch
from safetensors.torch import load_file

from model_export.train import TrainConfig, load_train_config, snapshot, train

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


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path: Path) -> None:
    straight = train(TrainConfig(**TINY, out_dir=str(tmp_path / "a")))
    train(TrainConfig(**dict(TINY, steps=2), out_dir=str(tmp_path / "b")))
    resumed = train(TrainConfig(**TINY, out_dir=str(tmp_path / "b")), resume=True)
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


def test_training_lowers_the_loss_on_a_fixed_batch(tmp_path: Path) -> None:
    import json

    from model_export.batching import network_inputs
    from model_export.config import get_config
    from model_export.data.synthetic import render_sample
    from model_export.mvs2d import MVS2D
    from model_export.train import depth_loss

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
