"""Consistency fusion and the TSDF mesh on a scene of known geometry (``box_room``), and
``scan --fuse --mesh`` on the sample scene against a live server."""

import re
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import box_room
import numpy as np
import pytest
from conftest import EXAMPLE
from PIL import Image
from plyfile import PlyData

from mvs2d_client import data
from mvs2d_client.cli import main
from mvs2d_client.fusion import FrameMaps, FusionFrame, FusionSettings, fuse, refined_depths
from mvs2d_client.scene import opencv_world_to_camera

FRAMES = 12
EXACT = FusionSettings(max_relative_depth=0.01, max_pixel_error=1.0, refine=False)
"""Agreement within 1% and 1 px, for exact depth (the defaults, 10% and 4 px, are for
estimated depth; a mean across an edge may then lie up to 10% of the depth off the surface).
Not refined: these frames' colour is a gradient of the image, not the scene's texture."""
EXACT_OPTIONS = ["--fuse-depth-error", "0.01", "--fuse-pixel-error", "1", "--no-fuse-refine"]
ON_SURFACE_M = 0.02
"""Fused points of exact depth lie within 2 cm of the surface: a point is the mean of points on
the surface, off it only where they straddle an edge (within the 1% depth agreement)..."""
NEAR_SURFACE_M, NEAR_SURFACE_SHARE = 1e-3, 0.98
"""... and 98% of them within 1 mm (measured: 99.0%; the median is float32 rounding)."""

OPENGL = np.diag([1.0, -1, -1, 1])


def exact_frames(wrong: int | None = None) -> list[FusionFrame]:
    """The box room's frames with exact depth (frame ``wrong``: depth x 1.3)."""
    frames = []
    for i, pose in enumerate(box_room.camera_to_world(FRAMES)):
        depth = box_room.render_depth(pose) * (1.3 if i == wrong else 1.0)
        maps = FrameMaps(depth, np.ones_like(depth), box_room.colour(depth.shape))
        frames.append(FusionFrame(f"{i:06d}", box_room.K, np.linalg.inv(pose), lambda m=maps: m))
    return frames


def read_points(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xyz, normals and colours [M, 3] of a fused PLY, read with plyfile."""
    vertex = PlyData.read(str(path))["vertex"]
    column = lambda *names: np.stack([np.asarray(vertex[n]) for n in names], 1)  # noqa: E731
    return column("x", "y", "z"), column("nx", "ny", "nz"), column("red", "green", "blue")


def test_exact_depth_fuses_onto_the_surface(tmp_path: Path) -> None:
    report = fuse(exact_frames(), tmp_path / "fused.ply", EXACT)
    points, normals, colours = read_points(tmp_path / "fused.ply")
    assert len(points) == report.points > 0.5 * FRAMES * np.prod(box_room.SIZE)
    distance = box_room.surface_distance(points.astype(np.float64))
    assert np.mean(distance < NEAR_SURFACE_M) > NEAR_SURFACE_SHARE and distance.max() < ON_SURFACE_M
    lengths = np.linalg.norm(normals, axis=1)
    assert np.mean(np.abs(lengths - 1) < 1e-3) > 0.95  # unit normals (0 only at depth edges)
    floor = np.abs(points[:, 2]) < 1e-3  # on the floor (z = 0): normals point up
    assert floor.sum() > 100 and np.mean(normals[floor, 2] > 0.99) > 0.9
    assert colours.dtype == np.uint8 and len(np.unique(colours[:, 0])) > 10


def test_a_frame_no_neighbour_confirms_leaves_no_points(tmp_path: Path) -> None:
    """Frame 5's depth is 1.3x the truth. With two agreeing views within 1% required, nothing of
    it is kept; with one (the defaults, or within 1%), under 1% (pixels whose wrong ray happens to meet another
    surface where a neighbour sees it), and all kept points stay on the surface."""
    wrong, pixels = 5, np.prod(box_room.SIZE)
    strict = fuse(
        exact_frames(wrong),
        tmp_path / "strict.ply",
        FusionSettings(min_agreeing=2, max_relative_depth=0.01, refine=False),
    )
    assert strict.kept[f"{wrong:06d}"] == 0
    default = fuse(exact_frames(wrong), tmp_path / "fused.ply", FusionSettings(refine=False))
    assert default.kept[f"{wrong:06d}"] < 0.01 * pixels
    assert all(default.kept[f"{i:06d}"] > 0.8 * pixels for i in range(FRAMES) if i != wrong)
    exact = fuse(exact_frames(wrong), tmp_path / "exact.ply", EXACT)
    assert exact.kept[f"{wrong:06d}"] < 0.01 * pixels
    # min_agreeing 0 keeps every pixel with depth (averaged where neighbours agree), wrong or not
    unfiltered = fuse(exact_frames(wrong), tmp_path / "all.ply", replace(EXACT, min_agreeing=0))
    assert unfiltered.kept == {f"{i:06d}": pixels for i in range(FRAMES)}
    for name in ("strict.ply", "exact.ply"):
        points, _, _ = read_points(tmp_path / name)
        assert box_room.surface_distance(points.astype(np.float64)).max() < ON_SURFACE_M


TEXTURED_SCALE = 4
"""The textured box room is rendered at 4x :data:`box_room.SIZE` (192 x 256)."""


def textured_views(frames: int = 8) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """World-to-camera poses [F, 4, 4], exact depths and grey images of the textured box room."""
    from mvs2d_client.photometric import grey_of

    poses = box_room.camera_to_world(frames)
    depths = [box_room.render_depth(pose, TEXTURED_SCALE) for pose in poses]
    greys = [
        grey_of(box_room.render_texture(pose, depth, TEXTURED_SCALE))
        for pose, depth in zip(poses, depths, strict=True)
    ]
    return np.linalg.inv(poses), depths, greys


@pytest.mark.parametrize("factor", [1.06, 0.95, 1.0])
def test_photometric_refinement_mends_a_smooth_depth_error(factor: float) -> None:
    """Depth off by a factor (the network's errors are smooth) comes back to the surface where
    the texture is seen by the neighbours; exact depth stays; pixels not moved keep their depth."""
    from mvs2d_client.photometric import refine_depth
    from mvs2d_client.scene import choose_references

    world_to_camera, depths, greys = textured_views()
    k, frame = box_room.intrinsics(TEXTURED_SCALE), 6
    neighbours = choose_references(world_to_camera, frame, "world_to_camera", 4)
    given = depths[frame] * factor
    refined, moved = refine_depth(
        given,
        greys[frame],
        k,
        world_to_camera[frame],
        [(greys[j], k, world_to_camera[j]) for j in neighbours],
    )
    error = np.abs(refined / depths[frame] - 1)
    assert moved.mean() > 0.75 and np.median(error[moved]) < 0.003, (moved.mean(), np.median(error))
    assert np.mean(error < 0.01) > 0.75  # the rest: where the neighbours do not see the pixel
    np.testing.assert_array_equal(refined[~moved], given[~moved])


def test_photometric_refinement_leaves_untextured_depth_alone() -> None:
    from mvs2d_client.photometric import refine_depth

    world_to_camera, depths, greys = textured_views()
    k, flat = box_room.intrinsics(TEXTURED_SCALE), np.full_like(greys[0], 0.5)
    given = depths[3] * 1.06
    refined, moved = refine_depth(
        given, flat, k, world_to_camera[3], [(flat, k, world_to_camera[j]) for j in (2, 4)]
    )
    assert not moved.any()
    np.testing.assert_array_equal(refined, given)


def test_refined_fusion_lies_nearer_the_surface_and_needs_colour(
    tmp_path: Path, monkeypatch
) -> None:
    """Every frame's depth 6% too far (a shared bias the consistency check cannot see): fused
    as it is, its points lie off the surface; refined first (``refined_depths`` gives those
    maps), they come back onto it. The
    refined maps wait in a temporary folder while fusing, removed after; unrefined, there is
    none."""
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    world_to_camera, depths, greys = textured_views()
    k = box_room.intrinsics(TEXTURED_SCALE)
    frames = [
        FusionFrame(
            f"{i:06d}",
            k,
            pose,
            lambda d=depth, g=grey: FrameMaps(
                d * 1.06, np.ones_like(d), np.repeat(np.uint8(g * 255)[..., None], 3, 2)
            ),
        )
        for i, (pose, depth, grey) in enumerate(zip(world_to_camera, depths, greys, strict=True))
    ]
    distances = {}
    folders: list[int] = []  # while fusing, each frame: how many folders the fusion made
    count_folders = lambda _: folders.append(len(list(temp.glob("mvs2d-fusion-*"))))  # noqa: E731
    for refine in (False, True):
        folders.clear()
        fuse(frames, tmp_path / f"{refine}.ply", FusionSettings(refine=refine), count_folders)
        assert set(folders) == {int(refine)}, folders
        points, _, _ = read_points(tmp_path / f"{refine}.ply")
        distances[refine] = np.median(box_room.surface_distance(points.astype(np.float64)))
    assert distances[False] > 0.05 and distances[True] < 0.01, distances
    assert not list(temp.iterdir())
    refined = list(refined_depths(frames))  # what fusion fuses, frame by frame
    errors = [np.median(np.abs(r / d - 1)[d > 0]) for r, d in zip(refined, depths, strict=True)]
    assert len(refined) == len(frames) and max(errors) < 0.01, errors
    grey_frames = [replace(f, read=lambda f=f: replace(f.read(), colour=None)) for f in frames]
    with pytest.raises(ValueError, match="000000: photometric refinement needs the frame's colour"):
        fuse(grey_frames, tmp_path / "grey.ply")


def test_fusion_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="min_agreeing"):
        FusionSettings(neighbours=2, min_agreeing=3)
    with pytest.raises(ValueError, match="window"):
        FusionSettings(neighbours=4, window=3)
    with pytest.raises(ValueError, match="thresholds must be > 0"):
        FusionSettings(max_pixel_error=float("nan"))
    with pytest.raises(ValueError, match=r"min_confidence must be in \[0, 1\], got 1.5"):
        FusionSettings(min_confidence=1.5)
    from mvs2d_client.mesh import MeshSettings

    with pytest.raises(ValueError, match="maximum depth must be > 0, got 0"):
        MeshSettings(max_depth_m=0)


def test_maps_of_another_size_are_refused_naming_the_frame(tmp_path: Path) -> None:
    """A colour image or confidence map that is not the depth map's size stops fusion with the
    frame's name (the flat pixel indices would otherwise read the wrong pixels)."""
    height, width = box_room.SIZE
    for what in ("colour", "confidence"):
        frames = exact_frames()
        maps = frames[3].read()
        cut = {"depth": maps.depth, "confidence": maps.confidence, "colour": maps.colour}
        cut[what] = cut[what][:-1]
        frames[3].read = lambda c=cut: FrameMaps(c["depth"], c["confidence"], c["colour"])
        message = f"000003: {what} {width}x{height - 1} and depth {width}x{height} differ"
        with pytest.raises(ValueError, match=message):
            fuse(frames, tmp_path / "fused.ply")
        assert not (tmp_path / "fused.ply").exists()


def done_scan(root: Path, convention: str, axes: str, wrong: int | None = None) -> Path:
    """A ScanNet-style folder of the box room with poses in ``convention`` and ``axes``, and in
    ``root/out`` the files of a finished scan with exact depth (frame ``wrong``: x 1.3)."""
    for sub in ("rgb", "pose", "out"):
        (root / sub).mkdir(parents=True)
    np.savetxt(root / "intrinsics.txt", box_room.K)
    for i, pose in enumerate(box_room.camera_to_world(FRAMES)):
        name = f"{i:06d}"
        depth = (box_room.render_depth(pose) * (1.3 if i == wrong else 1.0)).astype(np.float32)
        Image.fromarray(box_room.colour(depth.shape)).save(root / "rgb" / f"{name}.jpg")
        given = pose @ OPENGL if axes == "opengl" else pose
        given = np.linalg.inv(given) if convention == "world_to_camera" else given
        np.savetxt(root / "pose" / f"{name}.txt", given)
        np.testing.assert_allclose(
            opencv_world_to_camera(given, convention, axes) @ pose, np.eye(4), atol=1e-9
        )
        data.write_npy(root / "out" / f"{name}_depth.npy", depth)
        data.write_npy(root / "out" / f"{name}_confidence.npy", np.ones_like(depth))
        data.write_depth_png(root / "out" / f"{name}_depth.png", depth)
    return root


@pytest.mark.parametrize("axes", ["opencv", "opengl"])
@pytest.mark.parametrize("convention", ["world_to_camera", "camera_to_world"])
def test_scan_fuse_writes_the_world_frame(tmp_path: Path, capsys, convention, axes) -> None:
    """``scan --fuse`` on a finished scan reads the files on disk (no server is running) and
    writes points in the world frame of the poses, whatever their convention and axes."""
    folder = done_scan(tmp_path / "room", convention, axes, wrong=7)
    options = ["--pose-convention", convention, "--axes", axes, "--fuse", *EXACT_OPTIONS]
    server = ["--server", "http://127.0.0.1:9", "--retries", "0"]
    assert main([*server, "scan", str(folder), "--out", str(folder / "out"), *options]) == 0
    printed = capsys.readouterr()
    summary = printed.out
    assert f"0 frames written, {FRAMES} already done, 0 failed" in summary
    assert "fuse: 100%" in printed.err and f"{FRAMES}/{FRAMES}" in printed.err  # progress
    count = int(re.search(r"fused (\d+) points from 12 frames", summary)[1])
    points, _, _ = read_points(folder / "out" / "fused.ply")
    assert len(points) == count > 0
    distance = box_room.surface_distance(points.astype(np.float64))
    assert np.mean(distance < NEAR_SURFACE_M) > NEAR_SURFACE_SHARE and distance.max() < ON_SURFACE_M
    # nothing of frame 7, whose depth file is 1.3x the truth: its points would lie off the surface


def test_tsdf_mesh_of_exact_depth(tmp_path: Path) -> None:
    pytest.importorskip("open3d", reason="the mesh extra (Open3D) is not importable here")
    from mvs2d_client.mesh import MeshSettings, TsdfMesh

    mesh = TsdfMesh(MeshSettings(voxel_m=0.04, truncation_m=0.16), metres_per_unit=1.0)
    fuse(exact_frames(), tmp_path / "fused.ply", EXACT, consumer=mesh)
    vertices, triangles = mesh.write(tmp_path / "mesh.ply")
    ply = PlyData.read(str(tmp_path / "mesh.ply"))
    assert ply["vertex"].count == vertices > 1000 and ply["face"].count == triangles > 1000
    xyz = np.stack([np.asarray(ply["vertex"][n], np.float64) for n in "xyz"], 1)
    distance = box_room.surface_distance(xyz)
    assert np.median(distance) < 0.01 and np.percentile(distance, 95) < 0.04  # a voxel


def test_scan_mesh_of_a_done_scan(tmp_path: Path, capsys) -> None:
    pytest.importorskip("open3d", reason="the mesh extra (Open3D) is not importable here")
    folder = done_scan(tmp_path / "room", "camera_to_world", "opencv")
    options = [
        "--pose-convention",
        "camera_to_world",
        "--mesh",
        "--mesh-voxel",
        "0.04",
        *EXACT_OPTIONS,
    ]
    assert main(["scan", str(folder), "--out", str(folder / "out"), *options]) == 0
    summary = capsys.readouterr().out
    vertices, triangles = (
        int(v) for v in re.search(r"mesh: (\d+) vertices, (\d+) triangles", summary).groups()
    )
    ply = PlyData.read(str(folder / "out" / "mesh.ply"))
    assert ply["vertex"].count == vertices > 1000 and ply["face"].count == triangles > 1000
    xyz = np.stack([np.asarray(ply["vertex"][n], np.float64) for n in "xyz"], 1)
    assert np.median(box_room.surface_distance(xyz)) < 0.01


def test_scan_fuse_on_the_sample_and_resumed(server, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    args = ["--server", server.url, "scan", str(EXAMPLE), "--out", str(out)]
    args += ["--pose-convention", "camera_to_world", "--fuse"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "4 frames written" in first and "depth refined photometrically" in first
    count = int(re.search(r"fused (\d+) points from 4 frames", first)[1])
    assert PlyData.read(str(out / "fused.ply"))["vertex"].count == count
    before = (out / "000001_depth.npy").stat().st_mtime_ns
    assert main(args) == 0  # resumed: nothing to compute, fused from the files
    second = capsys.readouterr().out
    assert "0 frames written, 4 already done" in second and f"fused {count} points" in second
    assert (out / "000001_depth.npy").stat().st_mtime_ns == before


def test_scan_mesh_without_open3d_stops_before_any_frame(tmp_path: Path, capsys) -> None:
    """Nothing listens at the URL: the command must stop before it sends a frame, not after
    scanning them all."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("Open3D is importable here: the mesh extra is installed")
    out = tmp_path / "out"
    args = ["--server", "http://127.0.0.1:9", "--retries", "0", "scan", str(EXAMPLE)]
    args += ["--out", str(out), "--pose-convention", "camera_to_world", "--mesh"]
    assert main(args) == 2
    assert "--mesh needs Open3D: pip install 'mvs2d-client[mesh]'" in capsys.readouterr().err
    assert not out.exists()


def test_scan_fuse_without_pillow_asks_for_it_or_no_refinement(tmp_path: Path) -> None:
    """The refinement reads the images: without Pillow (hidden from a child interpreter) the
    command stops before any frame and names both ways on; --no-fuse-refine passes that check."""
    hide_pillow = "import sys; sys.modules['PIL'] = None; from mvs2d_client.cli import main; "
    hide_pillow += "sys.exit(main(sys.argv[1:]))"
    args = ["--server", "http://127.0.0.1:9", "--retries", "0", "scan", str(EXAMPLE)]
    args += ["--out", str(tmp_path / "out"), "--pose-convention", "camera_to_world", "--fuse"]
    run = lambda *extra: subprocess.run(  # noqa: E731
        [sys.executable, "-c", hide_pillow, *args, *extra], capture_output=True, text=True
    )
    refused = run()
    assert refused.returncode == 2 and "give --no-fuse-refine" in refused.stderr
    assert "mvs2d-client[images]" in refused.stderr and not (tmp_path / "out").exists()
    assert "give --no-fuse-refine" not in run("--no-fuse-refine").stderr


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (
            ["--fuse", "--fuse-agree", "5"],
            "fusion: need 0 <= min_agreeing (5) <= neighbours (4): --fuse-agree is over "
            "--fuse-neighbours",
        ),
        (
            ["--mesh", "--mesh-voxel", "0.1", "--mesh-truncation", "0.05"],
            "mesh: need 0 < voxel size < truncation distance (--mesh-voxel 0.1, "
            "--mesh-truncation 0.05)",
        ),
        (["--eval", "--min-depth", "5", "--max-depth", "2"], "--min-depth 5 must be under"),
    ],
)
def test_options_that_do_not_fit_together_stop_before_any_frame(
    tmp_path: Path, capsys, options: list[str], message: str
) -> None:
    """Each option is in range, together they are not: exit 2 before the scan starts (nothing
    listens at the URL, and OUT is not made)."""
    out = tmp_path / "out"
    args = ["--server", "http://127.0.0.1:9", "--retries", "0", "scan", str(EXAMPLE)]
    assert main([*args, "--out", str(out), "--pose-convention", "camera_to_world", *options]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_more_neighbours_than_the_default_window(tmp_path: Path, capsys) -> None:
    """--fuse-neighbours 9 (over the 8 frames' maps fusion keeps by default) fuses: the window
    grows with it."""
    folder = done_scan(tmp_path / "room", "camera_to_world", "opencv")
    args = ["--server", "http://127.0.0.1:9", "scan", str(folder), "--out", str(folder / "out")]
    options = ["--pose-convention", "camera_to_world", "--fuse", "--fuse-neighbours", "9"]
    assert main([*args, *options]) == 0
    assert "of 9 neighbours" in capsys.readouterr().out


def test_scan_out_that_is_a_file_is_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "out").write_text("not a folder")
    args = ["--server", "http://127.0.0.1:9", "scan", str(EXAMPLE), "--out", str(tmp_path / "out")]
    assert main([*args, "--pose-convention", "camera_to_world"]) == 2
    assert f"--out: {tmp_path / 'out'} is a file; give a folder" in capsys.readouterr().err
