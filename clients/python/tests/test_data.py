"""Readers, reference choice and writers (no server needed)."""

from pathlib import Path

import numpy as np
import pytest

from mvs2d_client import colmap, data, scene


def rotation(axis, angle_deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(angle_deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    w = np.sqrt(max(0.0, 1 + np.trace(r))) / 2
    return (
        w,
        (r[2, 1] - r[1, 2]) / (4 * w),
        (r[0, 2] - r[2, 0]) / (4 * w),
        (r[1, 0] - r[0, 1]) / (4 * w),
    )


def test_colmap_text_model_round_trip(tmp_path: Path) -> None:
    poses = {}
    lines = ["# Image list with two lines of data per image:"]
    names = ["b frame 1.jpg", "a frame 0.jpg"]  # names with spaces, listed out of order
    for i, (axis, angle, t) in enumerate(
        [((0, 1, 0), 10, (0.1, 0, 2)), ((1, 1, 0), -25, (-0.3, 0.2, 1.5))]
    ):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation(axis, angle), t
        poses[Path(names[i]).stem] = pose
        q = quaternion(pose[:3, :3])
        lines += [
            f"{i + 1} {q[0]} {q[1]} {q[2]} {q[3]} {t[0]} {t[1]} {t[2]} {i + 1} {names[i]}",
            "",
        ]
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "cameras.txt").write_text(
        "# Camera list\n1 PINHOLE 640 480 500 510 320.5 240.5\n2 OPENCV 640 480 500 500 320 240 0 0 0 0\n"
    )
    model = colmap.read_colmap_text(tmp_path, tmp_path / "images")
    assert [f.name for f in model.frames] == ["a frame 0", "b frame 1"]  # sorted by image name
    assert model.frames[0].image == tmp_path / "images" / "a frame 0.jpg"
    assert model.pose_convention == "world_to_camera" and model.unit_scale is None
    with pytest.raises(ValueError, match="up to scale"):
        model.metres_per_unit()
    for frame in model.frames:
        np.testing.assert_allclose(frame.pose, poses[frame.name], atol=1e-12)
    # COLMAP's pixel origin is the corner of the top-left pixel: the principal point moves by -0.5
    np.testing.assert_allclose(
        model.frames[1].intrinsics, [[500, 0, 320], [0, 510, 240], [0, 0, 1]]
    )
    assert colmap.read_colmap_text(tmp_path, tmp_path, unit_scale=0.05).metres_per_unit() == 0.05
    (tmp_path / "cameras.txt").write_text("1 OPENCV 640 480 500 500 320 240 0.1 0 0 0\n")
    with pytest.raises(ValueError, match="distortion .* is not zero"):
        colmap.read_colmap_text(tmp_path, tmp_path)
    (tmp_path / "cameras.txt").write_text("1 FISHEYE 640 480 500 320 240 0.1\n")
    with pytest.raises(ValueError, match="FISHEYE is not supported"):
        colmap.read_colmap_text(tmp_path, tmp_path)


def test_references_are_chosen_by_baseline_and_angle() -> None:
    poses = np.repeat(np.eye(4)[None], 5, 0)
    poses[1, 0, 3] = 0.01  # too close
    poses[2, 0, 3] = 0.2  # ideal
    poses[3, 0, 3] = 0.45
    poses[4, 0, 3] = 0.2
    poses[4, :3, :3] = rotation((0, 1, 0), 40)  # too rotated
    assert scene.choose_references(poses, 0, "world_to_camera", count=2) == [2, 3]
    assert scene.choose_references(poses, 0, "world_to_camera", count=5, max_angle_deg=60) == [
        2,
        4,
        3,
    ]


def test_frames_given_fewer_references_than_asked_are_named() -> None:
    """Frames with none fail on their own and are not counted; the rest short of the count are
    named with what they got, the first few by name."""
    assert scene.fewer_references_warning({"a": 2, "b": 2}, 2) is None
    line = scene.fewer_references_warning({"c": 1, "a": 2, "b": 0, "d": 3}, 3)
    assert line is not None
    assert line.startswith("2 of 4 frames got fewer than the 3 references asked: a (2), c (1) (")
    assert scene.reference_windows() in line
    many = scene.fewer_references_warning({f"{i:03d}": 1 for i in range(7)}, 2, listed=2)
    assert many is not None and "000 (1), 001 (1) and 5 more (" in many


def test_intrinsics_files_take_3x3_stacked_or_scannets_4x4(tmp_path) -> None:
    k = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    path = tmp_path / "intrinsic_color.txt"
    np.savetxt(path, np.block([[k, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    np.testing.assert_array_equal(data.read_intrinsics(path), k[None])
    np.savetxt(path, np.concatenate([k, 2 * k]))
    np.testing.assert_array_equal(data.read_intrinsics(path), [k, 2 * k])
    np.savetxt(path, k[:2])
    with pytest.raises(ValueError, match=r"expected a 3x3 or 4x4 matrix, got \(2, 3\)"):
        data.read_intrinsics(path)


def test_text_matrices_that_are_not_numbers_name_their_file(tmp_path) -> None:
    path = tmp_path / "intrinsics.json"
    path.write_text('{"fx": 500}')
    with pytest.raises(ValueError, match=r"intrinsics\.json: not rows of numbers \(could not"):
        data.read_numbers(path)
    path.write_text("1 2\n3 4\n")
    np.testing.assert_array_equal(data.read_numbers(path), [[1, 2], [3, 4]])


@pytest.mark.parametrize("convention", scene.POSE_CONVENTIONS)
def test_references_are_the_same_at_every_unit(convention: str) -> None:
    """A trajectory in metres and the same one in units of 1/u m give the same neighbours once
    the scale is given; without it, the windows (metres) see other baselines."""
    rng = np.random.default_rng(3)
    camera_to_world = np.repeat(np.eye(4)[None], 12, 0)
    for i, pose in enumerate(camera_to_world):
        pose[:3, :3] = rotation(rng.normal(size=3), rng.uniform(0, 25))
        pose[:3, 3] = [0.12 * i, 0.02 * np.sin(i), 1.5 + 0.05 * np.cos(i)]
    metric = np.linalg.inv(camera_to_world) if convention == "world_to_camera" else camera_to_world
    expected = [scene.choose_references(metric, i, convention, count=3) for i in range(12)]
    assert any(expected) and any(len(e) < 3 for e in expected)  # the windows matter here
    for units_per_metre in (0.01, 0.0452**-1, 100.0):
        scaled = camera_to_world.copy()
        scaled[:, :3, 3] *= units_per_metre
        poses = np.linalg.inv(scaled) if convention == "world_to_camera" else scaled
        chosen = [
            scene.choose_references(poses, i, convention, 3, metres_per_unit=1 / units_per_metre)
            for i in range(12)
        ]
        assert chosen == expected, units_per_metre
        unscaled = [scene.choose_references(poses, i, convention, 3) for i in range(12)]
        assert unscaled != expected, units_per_metre


def test_no_reference_names_the_nearest_frame_and_the_scale() -> None:
    poses = np.repeat(np.eye(4)[None], 3, 0)
    poses[1, 0, 3], poses[2, 0, 3] = 0.5, 1.0  # 0.5 units = 0.0226 m at 0.0452 m per unit
    assert scene.choose_references(poses, 0, "world_to_camera", metres_per_unit=0.0452) == []
    reason = scene.no_reference_reason(poses, 0, "world_to_camera", 0.0452)
    assert "nearest is 0.0226 m away" in reason and "give --unit-scale" in reason


def test_a_frame_whose_pose_cannot_place_it_is_never_a_reference_and_has_none() -> None:
    """ScanNet writes -inf where tracking was lost; a singular or reflected matrix is no camera
    either. Such frames are named with their problem and left out; the others choose as before."""
    poses = np.repeat(np.eye(4)[None], 6, 0)
    for i in range(6):
        poses[i, 0, 3] = 0.2 * i
    poses[1] = -np.inf
    poses[2] = 0.0
    poses[3, :3, :3] = np.diag([1.0, 1.0, -1.0])  # a reflection
    poses[4, :3, :3] *= 1.01  # scaled, not orthonormal
    problems = scene.pose_problems(poses)
    assert problems[0] is None and problems[5] is None
    assert "NaN or Inf" in problems[1] and "last row" in problems[2]
    assert "determinant -1" in problems[3] and "not orthonormal" in problems[4]
    assert scene.choose_references(poses, 0, "world_to_camera", count=5, baseline_m=(0, 2)) == [5]
    for bad in (1, 2, 3, 4):
        assert scene.choose_references(poses, bad, "world_to_camera", count=5) == []
        reason = scene.no_reference_reason(poses, bad, "world_to_camera", 1.0)
        assert reason.startswith("unusable pose (" + problems[bad]), reason
    # the nearest frame a reason names is one with a usable pose (frame 5, 1 m away)
    assert "nearest is 1 m away" in scene.no_reference_reason(poses, 0, "world_to_camera", 1.0)
    assert "no other frame with a usable pose" in scene.no_reference_reason(
        poses[[0, 1]], 0, "world_to_camera", 1.0
    )


def test_writers(tmp_path: Path) -> None:
    from PIL import Image

    depth = np.array([[1.0, 2.5], [0.0, 70.0]], np.float32)
    assert (
        data.write_depth_png(tmp_path / "d.png", depth) == 2
    )  # 0 m and 70 m are not representable
    with Image.open(tmp_path / "d.png") as image:
        assert image.mode.startswith("I") and np.asarray(image).tolist() == [[1000, 2500], [0, 0]]
    data.write_npy(tmp_path / "d.npy", depth)
    np.testing.assert_array_equal(np.load(tmp_path / "d.npy"), depth)
    data.write_preview_png(tmp_path / "p.png", depth)
    with Image.open(tmp_path / "p.png") as image:
        assert image.size == (2, 2) and image.mode == "RGB"
    k = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    count = data.write_ply(
        tmp_path / "c.ply", depth, k, confidence=np.array([[1, 0.1], [1, 1]]), min_confidence=0.5
    )
    assert count == 2  # depth 0 and low confidence are left out
    content = (tmp_path / "c.ply").read_bytes()
    assert b"element vertex 2" in content and len(content.split(b"end_header\n")[1]) == 2 * 15
