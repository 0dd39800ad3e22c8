"""Low-rank matching: a fold keeps the network's logits where it keeps the rank of their form,
its keys get the fold's channels, and ``mvs2d-export --matching-ranks`` measures, records and
checks it."""

from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from live_server import running_server

from model_export.checkpoint import save_checkpoint
from model_export.evaluation import synthetic_test_split
from model_export.export import main as export_main
from model_export.export import random_inputs
from model_export.low_rank_matching import fold_matching, key_convolution, matching_moments
from model_export.mvs2d import MVS2D
from mvs2d_contract.onnx_io import load_model, reference_keys_name, split_graph
from service.engine import DepthEngine, EngineOptions

from fixtures import deterministic_model, example_query

VARIANT = "scannet_robust"
"""Three attention stages (layer2, layer3, layer4): one fold per stage."""


def _logits(model: MVS2D, seed: int = 5) -> dict[str, torch.Tensor]:
    inputs = [torch.from_numpy(v) for v in random_inputs(2, 64, 96, seed=seed)]
    with torch.inference_mode():
        out = model.eval()(*inputs)
    return {s: out[f"matching_logits_{s}"] for s in model.attention}


def _close(ours: torch.Tensor, theirs: torch.Tensor) -> bool:
    return bool((ours - theirs).abs().max() <= 1e-4 * theirs.abs().max())


@pytest.fixture(scope="module")
def model_and_moments() -> tuple[MVS2D, dict]:
    model = deterministic_model(VARIANT)
    return model, matching_moments(model, synthetic_test_split(2, (64, 96)))


def test_a_full_rank_fold_keeps_the_logits(model_and_moments) -> None:
    model, moments = model_and_moments
    folded = deterministic_model(VARIANT)
    channels = {s: model.attention[s].query.out_channels for s in model.attention}
    fold_matching(folded, moments, channels)
    for stage, logits in _logits(folded).items():
        assert _close(logits, _logits(model)[stage]), stage
    assert folded.attention["layer4"].layout == "similarity"  # as unfolded, at c = 128
    assert all(moments[s].energy(c) == pytest.approx(1.0) for s, c in channels.items())


def test_a_fold_to_the_rank_of_the_form_keeps_the_logits_and_one_below_does_not() -> None:
    """Keys of rank 3 at every stage: the query . key form has rank 3, so 3 channels hold it
    all and 2 do not."""
    model = deterministic_model(VARIANT)
    generator = torch.Generator().manual_seed(0)
    for stage in model.attention:
        key = key_convolution(model, stage)
        c, inputs = key.weight.shape[:2]
        low = torch.randn(c, 3, generator=generator) @ torch.randn(3, inputs, generator=generator)
        key.weight.data = low[..., None, None] / inputs**0.5
    moments = matching_moments(model, synthetic_test_split(2, (64, 96)))
    expected = _logits(model)
    for rank, keeps in ((3, True), (2, False)):
        folded = deterministic_model(VARIANT)
        folded.load_state_dict(model.state_dict())
        fold_matching(folded, moments, dict.fromkeys(model.attention, rank))
        inputs = random_inputs(2, 64, 96, seed=5)[1]
        keys = folded.reference_keys(torch.from_numpy(inputs))
        assert all(k.shape[2] == rank for k in keys.values())
        assert folded.attention["layer4"].layout == "sampled"  # the cheaper one at 3 channels
        for stage, logits in _logits(folded).items():
            assert _close(logits, expected[stage]) == keeps, (rank, stage)
        assert all((moments[s].energy(rank) > 0.999999) == keeps for s in model.attention)


def test_a_fold_refuses_a_rank_the_stage_cannot_take(model_and_moments) -> None:
    model, moments = model_and_moments
    with pytest.raises(ValueError, match=r"layer2: rank 33 is outside 1\.\.32"):
        fold_matching(deterministic_model(VARIANT), moments, {"layer2": 33})
    with pytest.raises(ValueError, match="layer1 is not an attention stage"):
        fold_matching(deterministic_model(VARIANT), moments, {"layer1": 4})


def test_export_folds_measures_and_records(tmp_path: Path, capsys) -> None:
    checkpoint = tmp_path / "ours.safetensors"
    model = deterministic_model("scannet")
    model.config = replace(model.config, training_resolution=(96, 128))  # a cheaper fit
    save_checkpoint(model, checkpoint, extra={"weights": "formula"})
    out = tmp_path / "m.onnx"
    command = ["--checkpoint", str(checkpoint), "--out", str(out)]
    assert export_main([*command, "--validation-scenes", "1", "--matching-ranks", "12"]) == 0
    printed = capsys.readouterr().out
    assert "layer2: queries and keys 32 -> 12 channels" in printed
    assert "verified against PyTorch" in printed
    graph, metadata = load_model(out)
    fold = metadata.matching_fold
    assert (fold["ranks"], fold["channels"]) == ({"layer2": 12}, {"layer2": 32})
    assert set(fold["data"]) == {
        "rendered validation scenes (1) at 96x128",
        "rendered validation scenes (1) at 480x640",
    }
    assert fold["fit"] == "16 rendered training scenes at 96x128"  # its training resolution
    assert abs(fold["absrel_change"]) <= 0.01
    assert metadata.weights == "formula; queries and keys folded to ranks 12"
    keys_part = split_graph(graph, metadata).keys
    (keys_output,) = keys_part.graph.output
    assert keys_output.name == reference_keys_name("layer2")
    assert keys_output.type.tensor_type.shape.dim[2].dim_value == 12
    # It serves like any model, and says what was done to it.
    query = example_query(working_resolution=(96, 128))
    maps = DepthEngine(out, EngineOptions(provider="cpu", precision="fp32")).estimate(query)
    assert maps.depth.shape == (480, 640) and np.isfinite(maps.depth).all()
    with running_server(out) as (url, _):
        info = httpx.get(f"{url}/v1/model").json()
    assert info["matching_fold"]["ranks"] == {"layer2": 12}
    assert info["weights"] == metadata.weights


def test_export_refuses_bad_ranks(tmp_path: Path, capsys) -> None:
    checkpoint = tmp_path / "ours.safetensors"
    save_checkpoint(deterministic_model("scannet"), checkpoint)
    out = tmp_path / "m.onnx"
    command = ["--checkpoint", str(checkpoint), "--out", str(out), "--validation-scenes", "1"]
    for ranks, says in (
        ("8,4", "2 ranks for the 1 attention stages ['layer2']"),
        ("0", "ranks must be positive"),
        ("x", "expected comma-separated integers"),
    ):
        with pytest.raises(SystemExit) as stop:
            export_main([*command, "--matching-ranks", ranks])
        assert stop.value.code == 2
        assert says in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        export_main([*command[:4], "--validation-scenes", "0", "--matching-ranks", "8"])
    assert stop.value.code == 2
    assert "--matching-ranks needs validation data" in capsys.readouterr().err
    assert export_main([*command, "--matching-ranks", "64"]) == 1
    assert "--matching-ranks: layer2: rank 64 is outside 1..32" in capsys.readouterr().err
    assert not out.exists()
