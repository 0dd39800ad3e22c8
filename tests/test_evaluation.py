"""mvs2d-eval: readers, the plane-sweep baseline and the table."""

import json
from pathlib import Path

import numpy as np
import pytest

from model_export.checkpoint import save_checkpoint
from model_export.evaluation import main as eval_main
from model_export.evaluation import scannet_folder

from fixtures import EXAMPLE, SCANNET, deterministic_model, needs_shared

NOT_A_MODEL = EXAMPLE / "metadata.json"
"""A file that exists and is no checkpoint or model."""


@needs_shared
def test_scannet_reader() -> None:
    (sample,) = scannet_folder(SCANNET, 2, [3, 4])
    assert (
        sample.images.shape == (3, 3, 480, 640)
        and sample.images.min() >= 0
        and sample.images.max() <= 1
    )
    assert sample.depth.shape == (480, 640) and 0.3 < np.median(sample.depth[sample.depth > 0]) < 4
    # the files store world-to-camera matrices: the reader keeps them
    np.testing.assert_allclose(
        sample.world_to_camera[0].numpy(), np.loadtxt(SCANNET / "pose" / "000002.txt")
    )


def test_eval_table_and_json(tmp_path: Path, capsys) -> None:
    save_checkpoint(deterministic_model("scannet"), tmp_path / "m.safetensors")
    out = tmp_path / "results.json"
    args = ["--checkpoint", f"deterministic={tmp_path / 'm.safetensors'}", "--plane-sweep"]
    args += ["--scannet", str(EXAMPLE), "--frames", "0", "1", "2"]
    args += ["--pose-convention", "camera_to_world", "--size", "96", "128", "--json", str(out)]
    assert eval_main(args) == 0
    table = capsys.readouterr().out
    assert "| deterministic | room at 96x128 |" in table and "| plane-sweep NCC |" in table
    rows = json.loads(out.read_text())
    assert [r["method"] for r in rows] == ["deterministic", "plane-sweep NCC"]
    # the plane sweep finds real structure: far better than its worst case, and better than
    # random weights (which know nothing about depth)
    sweep, random_net = rows[1], rows[0]
    assert sweep["abs_rel"] < 0.8 and sweep["delta_1.25"] > 0.35
    assert sweep["delta_1.25"] > random_net["delta_1.25"]
    assert all(np.isfinite(r["rmse"]) for r in rows)
    # one image per row: its median AbsRel is its AbsRel
    assert all(r["abs_rel_median"] == r["abs_rel"] for r in rows)
    assert "| abs_rel_median |" in table


def test_eval_runs_an_exported_model_on_an_execution_path(tmp_path: Path, capsys) -> None:
    """``--onnx NAME=PATH@provider/precision``: the bundled model on the sample scene, as the
    service runs it; a path that cannot run stops with its reason."""
    from service.settings import BUNDLED_MODEL

    out = tmp_path / "results.json"
    args = ["--onnx", f"bundled={BUNDLED_MODEL}@cpu/fp32", "--scannet", str(EXAMPLE)]
    args += ["--frames", "0", "1", "2", "--pose-convention", "camera_to_world", "--json", str(out)]
    assert eval_main(args) == 0
    assert "| bundled (cpu/fp32) | room at 192x256 |" in capsys.readouterr().out
    # the bundled model (v2.2) on its sample scene: AbsRel 0.047 at its training size (the default here)
    assert abs(json.loads(out.read_text())[0]["abs_rel"] - 0.0474) < 0.002
    with pytest.raises(SystemExit) as stopped:
        eval_main([*args[2:], "--onnx", f"bundled={BUNDLED_MODEL}@cpu/bf16"])
    assert stopped.value.code == 2
    assert "bf16 runs on the openvino provider only" in capsys.readouterr().err


def test_eval_resolutions_pose_noise_and_kinds(tmp_path: Path) -> None:
    """One row per resolution, clean and with pose noise, and per scene kind; noisy poses
    change the network's answer, kinds partition the split."""
    save_checkpoint(deterministic_model("scannet"), tmp_path / "m.safetensors")
    out = tmp_path / "results.json"
    args = ["--checkpoint", f"net={tmp_path / 'm.safetensors'}", "--synthetic", "3", "--by-kind"]
    args += ["--resolutions", "64x96,96x128", "--pose-noise", "1,0.02", "--json", str(out)]
    args += ["--pose-noise", "1,0", "--pose-noise", "1,0.02"]  # a repeat adds no rows
    assert eval_main(args) == 0
    results = json.loads(out.read_text())
    rows = {r["data"]: r for r in results}
    assert len(rows) == len(results)
    clean, noisy, turned = (
        "synthetic test (3) at 64x96",
        "synthetic test (3) at 64x96, poses +1.0 deg / 0.02 m",
        "synthetic test (3) at 64x96, poses +1.0 deg / 0.0 m",
    )
    assert {clean, noisy, turned, "synthetic test (3) at 96x128"} <= set(rows)
    assert len({rows[clean]["abs_rel"], rows[noisy]["abs_rel"], rows[turned]["abs_rel"]}) == 3
    kinds = [d for d in rows if d.startswith("synthetic test, ") and d.endswith("at 64x96")]
    counts = [int(d.split("(")[1].split(")")[0]) for d in kinds]
    assert len(kinds) == 2 and sum(counts) == 3
    for refused in ("1", "0,0"):
        with pytest.raises(SystemExit):
            eval_main(["--plane-sweep", "--synthetic", "1", "--pose-noise", refused])


def test_eval_pan_adds_rows_on_the_same_scenes_with_panning_references(
    tmp_path: Path, capsys
) -> None:
    out = tmp_path / "results.json"
    args = ["--plane-sweep", "--synthetic", "2", "--size", "64", "96", "--by-kind"]
    assert eval_main([*args, "--pan", "12", "--json", str(out)]) == 0
    rows = {r["data"]: r["abs_rel"] for r in json.loads(out.read_text())}
    panned = "synthetic test, references panned 12 deg (2) at 64x96"
    assert {"synthetic test (2) at 64x96", panned} <= set(rows)
    assert rows[panned] != rows["synthetic test (2) at 64x96"]
    assert any(d.startswith("synthetic test, references panned 12 deg, ") for d in rows)
    for bad in ("16", "-1", "wide"):
        with pytest.raises(SystemExit) as stopped:
            eval_main([*args, "--pan", bad])
        assert stopped.value.code == 2
        assert f"--pan: expected degrees, got {bad!r}" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--synthetic", "-3"], "argument --synthetic: expected a whole number >= 0, got '-3'"),
        (
            ["--synthetic", "1", "--resolutions", "64x96,100x128"],
            "100x128: height 100 must be a multiple of 32 in [64, 2048]",
        ),
        (["--synthetic", "1", "--size", "64", "4096"], "--size: 64x4096: width 4096 must be"),
        (["--synthetic", "1", "--pose-noise", "nan,0"], "pose noise must be finite and >= 0"),
        (["--synthetic", "1", "--frames", "2"], "--frames: a source and at least one reference"),
        (
            ["--synthetic", "1", "--onnx", "x=/no/such.onnx"],
            "argument --onnx: no file /no/such.onnx",
        ),
        (["--synthetic", "1", "--onnx", f"{NOT_A_MODEL}@cpu/fp32"], "expected NAME=PATH, got"),
        (["--synthetic", "1", "--onnx", f"x={NOT_A_MODEL}@cpu"], "NAME=PATH@PROVIDER/PRECISION"),
        (["--synthetic", "1", "--onnx", f"x={NOT_A_MODEL}"], "is not a loadable ONNX model"),
        (["--synthetic", "1", "--checkpoint", f"x={NOT_A_MODEL}"], "cannot read checkpoint"),
        (
            ["--synthetic", "1", "--official-checkpoint", f"x={NOT_A_MODEL}"],
            "expected NAME=PATH:VARIANT",
        ),
        (
            ["--synthetic", "1", "--official-checkpoint", f"x={NOT_A_MODEL}:scannet"],
            "UnpicklingError: Unsupported operand",
        ),
        (
            ["--synthetic", "1", "--json", "/no/such/folder/rows.json"],
            "argument --json: the folder /no/such/folder does not exist",
        ),
    ],
)
def test_eval_refuses_what_it_cannot_run_before_any_scene(
    options: list[str], message: str, capsys, tmp_path: Path
) -> None:
    """Each was a traceback (or NaN rows) after the first methods had run."""
    with pytest.raises(SystemExit) as stopped:
        eval_main(["--plane-sweep", *options])
    assert stopped.value.code == 2
    assert message in capsys.readouterr().err


def test_eval_names_what_a_scannet_folder_lacks(tmp_path: Path, capsys) -> None:
    (tmp_path / "rgb").mkdir()
    (tmp_path / "rgb" / "000002.jpg").write_bytes(b"")
    with pytest.raises(SystemExit) as stopped:
        eval_main(["--plane-sweep", "--scannet", str(tmp_path), "--frames", "2", "3"])
    assert stopped.value.code == 2
    err = capsys.readouterr().err
    assert f"--scannet {tmp_path}: no intrinsics.txt, depth/000002.png, pose/000002.txt," in err
    assert "rgb/000002.jpg" not in err.split("no ")[1].split(" (")[0]
