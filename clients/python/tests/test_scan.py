"""``mvs2d-client scan`` over a generated ScanNet-style folder: outputs, resume, --eval."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from folders import SIZE, make_scannet_folder
from PIL import Image

from mvs2d_client.cli import main
from mvs2d_client.metrics import depth_metrics


def test_scan_writes_resumes_and_evaluates(server, tmp_path: Path, capsys) -> None:
    folder = make_scannet_folder(tmp_path / "scene")
    out = tmp_path / "out"
    args = [
        "--server",
        server.url,
        "scan",
        str(folder),
        "--out",
        str(out),
        "--pose-convention",
        "camera_to_world",
    ]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "3 frames written, 0 already done, 0 failed" in first
    for stem in ("000000", "000001", "000002"):
        for suffix in ("_depth.png", "_depth.npy", "_confidence.npy", "_preview.png", ".ply"):
            assert (out / f"{stem}{suffix}").is_file(), stem + suffix
    kept = (out / "000000_depth.npy").stat().st_mtime_ns
    (out / "000002_depth.png").unlink()  # as if interrupted before this frame was finished
    assert main([*args, "--eval"]) == 0
    second = capsys.readouterr().out
    assert "1 frames written, 2 already done, 0 failed" in second
    assert (out / "000000_depth.npy").stat().st_mtime_ns == kept
    # --eval covers the frame it computed; check its numbers against numpy directly
    predicted = np.load(out / "000002_depth.npy")
    with Image.open(folder / "depth" / "000002.png") as image:
        gt = np.asarray(image, dtype=np.float64) / 1000
    expected = depth_metrics(predicted, gt, 0.3, 10.0)
    printed = dict(re.findall(r"^\s+(\S+) ([0-9.]+)$", second, re.MULTILINE))
    assert "depth metrics over 1 frames" in second
    for name in ("abs_rel", "rmse", "delta_1.25"):
        assert abs(float(printed[name]) - expected[name]) < 1e-4, name


def test_a_frame_without_a_pose_fails_alone_naming_why(server, tmp_path: Path, capsys) -> None:
    """ScanNet's -inf pose (tracking lost): that frame fails without a request, the others are
    written with references that have poses."""
    folder = make_scannet_folder(tmp_path / "scene")
    np.savetxt(folder / "pose" / "000001.txt", np.full((4, 4), -np.inf))
    out = tmp_path / "out"
    args = ["--server", server.url, "scan", str(folder), "--out", str(out)]
    assert main([*args, "--pose-convention", "camera_to_world"]) == 1
    printed, err = capsys.readouterr()
    assert "2 frames written, 0 already done, 1 failed" in printed
    assert "failed 000001: unusable pose (holds NaN or Inf" in printed
    assert "2 of 3 frames got fewer than the 2 references asked: 000000 (1), 000002 (1)" in err
    assert not (out / "000001_depth.npy").exists() and (out / "000002_depth.npy").is_file()


def test_scan_needs_the_pose_convention(tmp_path: Path, capsys) -> None:
    folder = make_scannet_folder(tmp_path / "scene")
    assert main(["scan", str(folder), "--out", str(tmp_path / "o")]) == 2
    assert "give --pose-convention" in capsys.readouterr().err


def test_a_folder_that_is_no_sequence_is_a_usage_error(tmp_path: Path, capsys) -> None:
    folder = make_scannet_folder(tmp_path / "scene")
    options = ["--out", str(tmp_path / "o"), "--pose-convention", "camera_to_world"]
    assert main(["scan", str(tmp_path / "missing"), *options]) == 2
    assert f"{tmp_path / 'missing'}: no such folder" in capsys.readouterr().err
    assert main(["scan", str(folder / "rgb"), *options]) == 2
    assert "neither a COLMAP text model (cameras.txt" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_more_references_than_a_frame_has_are_named_before_any_request(
    tmp_path: Path, capsys
) -> None:
    """Three frames can give each at most two: the warning comes before the requests (nothing
    listens at the URL, so every frame then fails)."""
    folder = make_scannet_folder(tmp_path / "scene")
    args = ["--server", "http://127.0.0.1:9", "--retries", "0", "scan", str(folder)]
    args += ["--out", str(tmp_path / "o"), "--pose-convention", "camera_to_world"]
    assert main([*args, "--references", "3"]) == 1
    err = capsys.readouterr().err
    assert (
        "warning: 3 of 3 frames got fewer than the 3 references asked: 000000 (2), 000001 (2), "
        "000002 (2) (a reference needs baseline" in err
    )
    assert main([*args, "--references", "2"]) == 1
    assert "references asked" not in capsys.readouterr().err


def test_connection_options_go_before_or_after_the_subcommand() -> None:
    from mvs2d_client.cli import DEFAULT_SERVER, build_parser

    parser = build_parser()
    tail = ["scan", "f", "--out", "o"]
    before = parser.parse_args(["--server", "http://a:1", "--retries", "5", *tail])
    after = parser.parse_args([*tail, "--server", "http://a:1", "--retries", "5"])
    neither = parser.parse_args(tail)
    for args in (before, after):
        assert (args.server, args.retries, args.timeout) == ("http://a:1", 5, 300.0)
    assert (neither.server, neither.retries) == (DEFAULT_SERVER, 3)
    depth = parser.parse_args(
        ["depth", "--source", "s", "--reference", "r", "--intrinsics", "k", "--timeout", "9"]
        + ["--poses", "a", "b", "--pose-convention", "camera_to_world", "--out", "o.png"]
    )
    assert depth.timeout == 9.0 and [p.name for p in depth.poses] == ["a", "b"]


def test_scan_runs_at_the_working_resolution_asked_for(server, tmp_path: Path, capsys) -> None:
    folder = make_scannet_folder(tmp_path / "scene")
    scan = ["--server", server.url, "scan", str(folder), "--pose-convention", "camera_to_world"]
    assert main([*scan, "--out", str(tmp_path / "default")]) == 0
    default = capsys.readouterr().out
    assert main([*scan, "--out", str(tmp_path / "asked"), "--working-resolution", "64x96"]) == 0
    asked = capsys.readouterr().out
    assert "3 frames written" in asked and "working resolution 96 wide x 64 high" in asked
    assert "working resolution" in default and "96 wide x 64 high" not in default
    coarse = np.load(tmp_path / "asked" / "000000_depth.npy")
    assert coarse.shape == SIZE and not np.array_equal(
        coarse, np.load(tmp_path / "default" / "000000_depth.npy")
    )
    # a size the service refuses fails each frame with the service's reason, and says so
    assert main([*scan, "--out", str(tmp_path / "odd"), "--working-resolution", "100x128"]) == 1
    refused = capsys.readouterr().out
    assert "0 frames written" in refused and "working_resolution" in refused


def test_refined_rotations_are_recorded_per_frame(server, tmp_path: Path, capsys) -> None:
    """With --refine-rotations each frame's ``_refinement.json`` holds a correction per
    reference and the depth's factor, as the server answered them; without it none is written."""
    folder = make_scannet_folder(tmp_path / "scene")
    scan = ["--server", server.url, "scan", str(folder), "--pose-convention", "camera_to_world"]
    scan += ["--working-resolution", "64x96"]
    assert main([*scan, "--out", str(tmp_path / "refined"), "--refine-rotations"]) == 0
    assert main([*scan, "--out", str(tmp_path / "plain")]) == 0
    capsys.readouterr()
    for stem in ("000000", "000001", "000002"):
        record = json.loads((tmp_path / "refined" / f"{stem}_refinement.json").read_text())
        assert set(record) == {"rotation_corrections_deg", "depth_scale_correction"}
        assert len(record["rotation_corrections_deg"]) == 2
        factor = record["depth_scale_correction"]
        assert 0.88 < factor < 1.13
        assert factor == 1.0 or max(record["rotation_corrections_deg"]) > 0
        assert not (tmp_path / "plain" / f"{stem}_refinement.json").exists()


def test_resuming_with_other_settings_says_so(server, tmp_path: Path, capsys) -> None:
    """Frames already done at one working resolution are kept on a run that asks another, and
    the run says which settings differ; a run with the first settings says nothing, nor one
    into a folder whose frames are all gone (its settings are then the record)."""
    folder = make_scannet_folder(tmp_path / "scene")
    scan = ["--server", server.url, "scan", str(folder), "--out", str(tmp_path / "out")]
    scan += ["--pose-convention", "camera_to_world"]
    assert main([*scan, "--working-resolution", "64x96"]) == 0
    assert "warning" not in capsys.readouterr().err
    (tmp_path / "out" / "000002_depth.png").unlink()
    assert main([*scan, "--references", "1"]) == 0
    printed = capsys.readouterr()
    assert "1 frames written, 2 already done" in printed.out
    assert (
        "warning: the 2 frames already done in " in printed.err
        and 'working_resolution: [64, 96] before, "the model\'s" now; references: 2 before, 1 now'
        in printed.err
    )
    assert main([*scan, "--working-resolution", "64x96"]) == 0
    assert "warning" not in capsys.readouterr().err
    for done in (tmp_path / "out").glob("*_depth.png"):
        done.unlink()  # no frame done: the record becomes the next run's settings
    assert main([*scan, "--references", "1"]) == 0
    (tmp_path / "out" / "000002_depth.png").unlink()
    assert main([*scan, "--references", "1"]) == 0
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--references", "0", "expected a whole number >= 1, got 0"),
        ("--references", "two", "expected a whole number, got 'two'"),
        ("--concurrency", "0", "expected a whole number >= 1, got 0"),
        ("--min-confidence", "1.5", "expected a number in [0, 1], got '1.5'"),
        ("--min-depth", "-1", "expected a number > 0, got '-1'"),
        ("--fuse-neighbours", "0", "expected a whole number >= 1, got 0"),
        ("--fuse-agree", "-1", "expected a whole number >= 0, got -1"),
        ("--fuse-depth-error", "0", "expected a number > 0, got '0'"),
        ("--fuse-pixel-error", "nan", "expected a finite number, got 'nan'"),
        ("--fuse-min-confidence", "-0.1", "expected a number in [0, 1], got '-0.1'"),
        ("--mesh-voxel", "inf", "expected a finite number, got 'inf'"),
        ("--mesh-truncation", "0", "expected a number > 0, got '0'"),
        ("--mesh-max-depth", "-3", "expected a number > 0, got '-3'"),
        ("--timeout", "0", "expected a number > 0, got '0'"),
        ("--retries", "-1", "expected a whole number >= 0, got -1"),
    ],
)
def test_numbers_out_of_range_are_usage_errors(
    option: str, value: str, message: str, capsys
) -> None:
    """Before any request: exit 2 naming the option and its range (they failed every frame, or
    only after the scan, or never)."""
    from mvs2d_client.cli import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["scan", "f", "--out", "o", option, value])
    assert exit_info.value.code == 2
    assert f"argument {option}: {message}" in capsys.readouterr().err


@pytest.mark.parametrize("text", ["288", "288x", "x384", "288x384.5", "288x384x2", "288*384"])
def test_a_malformed_working_resolution_is_a_usage_error(text: str, capsys) -> None:
    from mvs2d_client.cli import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["scan", "f", "--out", "o", "--working-resolution", text])
    assert exit_info.value.code == 2
    assert f"expected HxW in pixels such as 288x384, got {text!r}" in capsys.readouterr().err
    args = build_parser().parse_args(["scan", "f", "--out", "o", "--working-resolution", "288X384"])
    assert args.working_resolution == (288, 384)


def test_scan_prints_the_servers_warnings_per_frame(server, tmp_path: Path, capsys) -> None:
    """A frame saved with an EXIF orientation (which the server does not apply, and says so):
    the scan prints the warning for that frame and for each frame that used it as a reference,
    naming the frame and its references."""
    folder = make_scannet_folder(tmp_path / "scene")
    turned = folder / "rgb" / "000002.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6
    with Image.open(turned) as image:
        image.load()
    image.save(turned, quality=95, exif=exif)
    command = ["--server", server.url, "scan", str(folder), "--out", str(tmp_path / "out")]
    assert main([*command, "--pose-convention", "camera_to_world"]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning:" in line]
    assert any(
        re.search(r"warning: 000002 \(references [0-9, ]+\): source: EXIF orientation 6", w)
        for w in warnings
    ), warnings
    as_reference = [w for w in warnings if "references[" in w and "EXIF orientation 6" in w]
    assert as_reference and all("000002" in w.split(": references[")[0] for w in as_reference)
