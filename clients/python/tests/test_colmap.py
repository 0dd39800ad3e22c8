"""COLMAP models are up to scale: ``--unit-scale`` given or ``auto``, against the same frames with
metric poses (a model the test writes from the sample scene at a known scale)."""

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE
from folders import colmap_model
from PIL import Image

from mvs2d_client.cli import main
from mvs2d_client.colmap import read_colmap_text
from mvs2d_client.metrics import depth_metrics
from mvs2d_client.scale import TYPICAL_MEDIAN_DEPTH_M

AUTO_TOLERANCE = 0.25
"""``auto`` is within 25% of the true scale on the sample room (its sparse points' median depth
is 3.0 m, ``auto`` assumes 2.5 m: a ratio of 0.83)."""

UNITS_PER_METRE = 1 / 0.0452  # a real COLMAP reconstruction of ScanNet frames had this
FRAMES = ("000000", "000001", "000002", "000003")


def scan(server, folder: Path, out: Path, *options: str) -> int:
    return main(["--server", server.url, "scan", str(folder), "--out", str(out), *options])


def test_the_true_scale_gives_the_metric_depth(server, tmp_path, capsys) -> None:
    model = colmap_model(tmp_path / "colmap", UNITS_PER_METRE)
    assert scan(server, EXAMPLE, tmp_path / "m", "--pose-convention", "camera_to_world") == 0
    capsys.readouterr()
    assert scan(server, model, tmp_path / "c", "--unit-scale", str(1 / UNITS_PER_METRE)) == 0
    summary = capsys.readouterr().out
    assert "4 frames written" in summary
    assert f"1 unit = {1 / UNITS_PER_METRE:.6g} m (given)" in summary
    for stem in FRAMES:
        metric = np.load(tmp_path / "m" / f"{stem}_depth.npy")
        in_units = np.load(tmp_path / "c" / f"view {stem}_depth.npy")
        np.testing.assert_allclose(in_units / UNITS_PER_METRE, metric, rtol=1e-4, atol=1e-3)
        with (
            Image.open(tmp_path / "m" / f"{stem}_depth.png") as a,
            Image.open(tmp_path / "c" / f"view {stem}_depth.png") as b,
        ):
            png_m, png_c = np.asarray(a, np.int32), np.asarray(b, np.int32)
        assert np.abs(png_m - png_c).max() <= 1  # both metric millimetres


@pytest.mark.parametrize("units_per_metre", [0.01, 0.1, 1.0, UNITS_PER_METRE, 100.0])
def test_auto_recovers_the_scale(tmp_path, units_per_metre: float) -> None:
    model = colmap_model(tmp_path / "colmap", units_per_metre)
    scene = read_colmap_text(model, model / "images", unit_scale="auto")
    ratio = scene.metres_per_unit() * units_per_metre  # 1 where auto is exact
    assert abs(ratio - 1) <= AUTO_TOLERANCE, ratio
    median_m = np.median(np.concatenate([f.point_depths for f in scene.frames])) / units_per_metre
    assert ratio == pytest.approx(TYPICAL_MEDIAN_DEPTH_M / median_m, rel=1e-9)  # at every scale
    assert "auto" in scene.unit_scale.how


def test_auto_scan_reports_its_scale_and_evaluates(server, tmp_path, capsys):
    model = colmap_model(tmp_path / "colmap", UNITS_PER_METRE)
    assert scan(server, model, tmp_path / "out", "--unit-scale", "auto", "--eval") == 0
    summary = capsys.readouterr().out
    chosen = float(
        re.search(r"1 unit = ([0-9.e-]+) m \(auto: the median depth of \d+ ", summary)[1]
    )
    assert abs(chosen * UNITS_PER_METRE - 1) <= AUTO_TOLERANCE
    # --eval compares metric depth: the prediction in units times the chosen scale
    printed = dict(re.findall(r"^\s+(\S+) ([0-9.]+)$", summary, re.MULTILINE))
    expected = []
    for stem in FRAMES:
        predicted = np.load(tmp_path / "out" / f"view {stem}_depth.npy") * chosen
        with Image.open(model / "depth" / f"view {stem}.png") as image:
            expected.append(depth_metrics(predicted, np.asarray(image) / 1000.0, 0.3, 10.0))
    assert "depth metrics over 4 frames" in summary
    for name in ("abs_rel", "rmse"):
        assert abs(float(printed[name]) - np.mean([m[name] for m in expected])) < 1e-4, name


def test_depth_command_auto_scale(server, tmp_path, capsys) -> None:
    model = colmap_model(tmp_path / "colmap", UNITS_PER_METRE)
    scene = read_colmap_text(model, model / "images", unit_scale=1.0)
    pose_files = []
    for frame in scene.frames:
        pose_files.append(tmp_path / f"{frame.name}.txt")
        np.savetxt(pose_files[-1], frame.pose)
    source, *references = scene.frames
    np.savetxt(tmp_path / "K.txt", source.intrinsics)
    common = ["--server", server.url, "depth", "--source", str(source.image)]
    for frame in references:
        common += ["--reference", str(frame.image)]
    common += ["--intrinsics", str(tmp_path / "K.txt"), "--pose-convention", "world_to_camera"]
    common += ["--poses", *map(str, pose_files), "--unit-scale", "auto"]
    assert main([*common, "--out", str(tmp_path / "d.png")]) == 2
    assert "--unit-scale auto needs --points3d" in capsys.readouterr().err
    common += ["--points3d", str(model / "points3D.txt")]
    assert main([*common, "--out", str(tmp_path / "d.npy")]) == 0
    assert main([*common, "--out", str(tmp_path / "d.png")]) == 0
    chosen = float(re.search(r"1 unit = ([0-9.e-]+) m \(auto", capsys.readouterr().out)[1])
    assert abs(chosen * UNITS_PER_METRE - 1) <= AUTO_TOLERANCE
    in_units = np.load(tmp_path / "d.npy")
    with Image.open(tmp_path / "d.png") as image:
        millimetres = np.asarray(image, np.float64)
    expected = np.round(in_units * chosen * 1000)  # metric millimetres; 0 where not representable
    representable = (expected > 0) & (expected <= 65535)
    assert representable.any() and not millimetres[~representable].any()
    np.testing.assert_allclose(millimetres[representable], expected[representable], atol=1)


def test_options_that_do_not_fit_a_colmap_model(tmp_path, capsys) -> None:
    model = colmap_model(tmp_path / "colmap", UNITS_PER_METRE)
    out = str(tmp_path / "out")
    assert main(["scan", str(model), "--out", out]) == 2
    assert "COLMAP models are up to scale: give --unit-scale" in capsys.readouterr().err
    flags = ["--unit-scale", "auto", "--pose-convention", "camera_to_world"]
    assert main(["scan", str(model), "--out", out, *flags]) == 2
    assert "does not apply to a COLMAP model" in capsys.readouterr().err
    assert main(["scan", str(EXAMPLE), "--out", out, "--images", str(model)]) == 2
    assert "--images applies to COLMAP models only" in capsys.readouterr().err
    scannet = ["scan", str(EXAMPLE), "--out", out, "--pose-convention", "camera_to_world"]
    assert main([*scannet, "--unit-scale", "auto"]) == 2
    assert "needs a COLMAP model's sparse points" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["scan", str(model), "--out", out, "--unit-scale", "-1"])
    assert "a finite number of metres per unit > 0" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("where", "cameras", "message"),
    [
        ("colmap", "1 PINHOLE 160 120 0 0 80 60\n", "camera 1: focal lengths must be > 0"),
        ("scannet", "500 0 320\n0 nan 240\n0 0 1\n", "intrinsics.txt: holds NaN or Inf"),
        ("scannet", "500 0 320 0\n", "intrinsics.txt: expected a 3x3 or 4x4 matrix, got (1, 4)"),
    ],
)
def test_cameras_no_frame_could_use_are_refused_before_any_request(
    tmp_path, capsys, where: str, cameras: str, message: str
) -> None:
    """Every frame shares them: one error naming the file (nothing listens at the URL), not one
    422 per frame."""
    if where == "colmap":
        folder = colmap_model(tmp_path / "colmap", UNITS_PER_METRE)
        (folder / "cameras.txt").write_text(cameras)
        options = ["--unit-scale", "1"]
    else:
        folder = tmp_path / "room"
        for sub in ("rgb", "pose"):
            (folder / sub).mkdir(parents=True)
            (folder / sub / f"000000.{'jpg' if sub == 'rgb' else 'txt'}").write_bytes(
                (EXAMPLE / sub / f"000000.{'jpg' if sub == 'rgb' else 'txt'}").read_bytes()
            )
        (folder / "intrinsics.txt").write_text(cameras)
        options = ["--pose-convention", "camera_to_world"]
    out = tmp_path / "out"
    assert (
        main(["--server", "http://127.0.0.1:9", "scan", str(folder), "--out", str(out), *options])
        == 1
    )
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_auto_without_points_is_refused(tmp_path, capsys) -> None:
    model = colmap_model(tmp_path / "colmap", UNITS_PER_METRE, with_points=False)
    assert not (model / "points3D.txt").exists()
    assert main(["scan", str(model), "--out", str(tmp_path / "o"), "--unit-scale", "auto"]) == 1
    error = capsys.readouterr().err
    assert "--unit-scale auto needs sparse points" in error and "has 0" in error
    assert "give the scale in metres per unit" in error


def test_a_wrong_scale_says_why_no_reference_fits(server, tmp_path, capsys):
    model = colmap_model(tmp_path / "colmap", UNITS_PER_METRE)
    assert scan(server, model, tmp_path / "out", "--unit-scale", "1") == 1  # units taken as metres
    summary = capsys.readouterr().out
    assert "4 failed" in summary and "if the poses are not in metres, give --unit-scale" in summary
