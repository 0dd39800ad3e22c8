"""Readers, reference choice and writers (no server needed)."""

from pathlib import Path

import numpy as np
import pytest

from mvs2d_client import data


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
    poses = []
    lines = ["# Image list with two lines of data per image:"]
    for i, (axis, angle, t) in enumerate(
        [((0, 1, 0), 10, (0.1, 0, 2)), ((1, 1, 0), -25, (-0.3, 0.2, 1.5))]
    ):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation(axis, angle), t
        poses.append(pose)
        q = quaternion(pose[:3, :3])
        lines += [
            f"{i + 1} {q[0]} {q[1]} {q[2]} {q[3]} {t[0]} {t[1]} {t[2]} {i + 1} frame{i}.jpg",
            "",
        ]
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "cameras.txt").write_text(
        "# Camera list\n1 PINHOLE 640 480 500 510 320.5 240.5\n2 OPENCV 640 480 500 500 320 240 0 0 0 0\n"
    )
    frames = data.read_colmap_text(tmp_path, tmp_path / "images")
    assert [f.name for f in frames] == ["frame0", "frame1"]
    for frame, pose in zip(frames, poses, strict=True):
        np.testing.assert_allclose(frame.pose, pose, atol=1e-12)
    # COLMAP's pixel origin is the corner of the top-left pixel: the principal point moves by -0.5
    np.testing.assert_allclose(frames[0].intrinsics, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    (tmp_path / "cameras.txt").write_text("1 OPENCV 640 480 500 500 320 240 0.1 0 0 0\n")
    with pytest.raises(ValueError, match="distortion .* is not zero"):
        data.read_colmap_text(tmp_path, tmp_path)
    (tmp_path / "cameras.txt").write_text("1 FISHEYE 640 480 500 320 240 0.1\n")
    with pytest.raises(ValueError, match="FISHEYE is not supported"):
        data.read_colmap_text(tmp_path, tmp_path)


def test_references_are_chosen_by_baseline_and_angle() -> None:
    poses = np.repeat(np.eye(4)[None], 5, 0)
    poses[1, 0, 3] = 0.01  # too close
    poses[2, 0, 3] = 0.2  # ideal
    poses[3, 0, 3] = 0.45
    poses[4, 0, 3] = 0.2
    poses[4, :3, :3] = rotation((0, 1, 0), 40)  # too rotated
    assert data.choose_references(poses, 0, "world_to_camera", count=2) == [2, 3]
    assert data.choose_references(poses, 0, "world_to_camera", count=5, max_angle_deg=60) == [
        2,
        4,
        3,
    ]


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
