"""The default working resolution: chosen by measurement at export, recorded in the model, and
what the engine runs a request at when the request names none."""

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export.working_resolution import (
    latency_request,
    near_limit,
    pick_default,
    record_working_resolution,
)
from mvs2d_contract import ContractError
from mvs2d_contract.onnx_io import ModelMetadata, parse_sizes
from service.engine import DepthEngine, EngineOptions


def test_the_best_absrel_within_the_budget_wins_else_the_fastest() -> None:
    measured = {
        "192x256": {"absrel": 0.12, "seconds": 0.05},
        "288x384": {"absrel": 0.09, "seconds": 0.12},
        "480x640": {"absrel": 0.08, "seconds": 0.40},
    }
    assert pick_default(measured, 0.25)[0] == "288x384"
    assert pick_default(measured, 0.5)[0] == "480x640"
    chosen, rule = pick_default(measured, 0.01)
    assert chosen == "192x256" and "the fastest" in rule


def test_latencies_near_the_budget_are_named_on_either_side() -> None:
    measured = {
        "192x256": {"seconds": 0.10},
        "288x384": {"seconds": 0.24},
        "384x512": {"seconds": 0.27},
        "480x640": {"seconds": 0.30},
    }
    assert near_limit(measured, 0.25) == ["288x384", "384x512"]
    assert near_limit(measured, 0.5) == []


def test_sizes_parse_or_say_which_is_wrong() -> None:
    assert parse_sizes("192x256, 480x640") == [(192, 256), (480, 640)]
    with pytest.raises(ValueError, match="'192by256' is not HxW"):
        parse_sizes("192by256")
    with pytest.raises(
        ValueError, match=r"200x256: height 200 must be a multiple of 32 in \[64, 2048\]"
    ):
        parse_sizes("200x256")
    with pytest.raises(ValueError, match=r"192x4096: width 4096 must be a multiple of 32 in"):
        parse_sizes("192x4096")


def test_the_recorded_default_is_what_a_request_runs_at(exported_models, tmp_path: Path) -> None:
    model = tmp_path / "model.onnx"
    model.write_bytes(exported_models("scannet").read_bytes())
    before = DepthEngine(model, EngineOptions(warmup=False))
    assert before.metadata.default_resolution == before.metadata.training_resolution
    candidates = [(96, 128), (128, 160)]
    record = record_working_resolution(model, candidates, 1, [])
    assert set(record["candidates"]) == {"96x128", "128x160"}
    for measured in record["candidates"].values():
        assert measured["absrel"] > 0 and len(measured["data"]) == 1
        assert 0 < measured["seconds"] <= measured["median_seconds"]  # the fastest call rules
    assert tuple(record["chosen"]) in candidates and record["path"] == str(before.choice.path)
    engine = DepthEngine(model, EngineOptions(warmup=False))
    assert engine.metadata.working_resolution == record
    query = latency_request(2)  # 640x480: the default itself (4:3)
    assert engine.estimate(query).working_resolution == tuple(record["chosen"])


def test_a_bad_recorded_default_is_refused_and_an_older_file_has_none(exported_models) -> None:
    model = onnx.load(str(exported_models("scannet")), load_external_data=False)
    props = {p.key: p.value for p in model.metadata_props}
    older = {k: v for k, v in props.items() if k != "working_resolution"}
    assert ModelMetadata.from_props(older).working_resolution == {}
    bad = {**props, "working_resolution": json.dumps({"chosen": [200, 256]})}
    with pytest.raises(ContractError, match=r"working_resolution.chosen \[200, 256\]"):
        ModelMetadata.from_props(bad)
    assert np.prod(ModelMetadata.from_props(props).default_resolution) > 0


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--working-resolutions", "200x256"],
            "--working-resolutions: 200x256: height 200 must be a multiple of 32",
        ),
        (
            ["--working-resolutions", "192x256", "--validation-scenes", "0"],
            "--working-resolutions needs validation data",
        ),
    ],
)
def test_the_export_refuses_what_it_cannot_measure(tmp_path: Path, capsys, extra, message) -> None:
    from model_export.export import main

    command = ["--checkpoint", str(tmp_path / "none.safetensors"), "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as stopped:
        main(command + extra)
    assert stopped.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before any export
