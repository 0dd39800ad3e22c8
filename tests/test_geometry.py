"""The numpy geometry contract: conventions, validation, relative poses, resizing."""

import numpy as np
import pytest

from mvs2d_contract import (
    GeometryError,
    as_per_view_intrinsics,
    invert_rigid,
    principal_point_warnings,
    ref_from_source,
    scale_intrinsics,
    to_world_to_camera,
    validate_intrinsics,
    validate_poses,
)

from scenes import _axis_angle

K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])


def rigid(angle_deg: float, t: tuple[float, float, float], axis=(0.3, 1.0, 0.2)) -> np.ndarray:
    transform = np.eye(4)
    a = np.asarray(axis) / np.linalg.norm(axis)
    transform[:3, :3] = _axis_angle(a, np.deg2rad(angle_deg))
    transform[:3, 3] = t
    return transform


POSES = np.stack([rigid(10, (1, 2, 3)), rigid(-5, (1.2, 2, 2.9)), rigid(20, (0.8, 2.1, 3))])


def test_relative_pose_maps_source_points_into_reference_frames() -> None:
    world_point = np.array([0.3, -0.2, 4.0, 1.0])
    in_source = POSES[0] @ world_point
    relative = ref_from_source(POSES)
    for i in range(1, 3):
        np.testing.assert_allclose(relative[i - 1] @ in_source, POSES[i] @ world_point, atol=1e-12)


def test_camera_to_world_is_inverted() -> None:
    c2w = invert_rigid(POSES)
    np.testing.assert_allclose(to_world_to_camera(c2w, "camera_to_world"), POSES, atol=1e-12)


def test_opengl_axes_flip_y_and_z_of_the_camera() -> None:
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    gl_c2w = invert_rigid(POSES) @ flip  # camera axes: y up, z back
    np.testing.assert_allclose(
        to_world_to_camera(gl_c2w, "camera_to_world", axes="opengl"), POSES, atol=1e-12
    )
    gl_w2c = flip @ POSES
    np.testing.assert_allclose(
        to_world_to_camera(gl_w2c, "world_to_camera", axes="opengl"), POSES, atol=1e-12
    )


def test_unit_scale_converts_translations_to_metres() -> None:
    millimetres = POSES.copy()
    millimetres[:, :3, 3] *= 1000
    np.testing.assert_allclose(
        to_world_to_camera(millimetres, "world_to_camera", unit_scale=1e-3), POSES, atol=1e-12
    )


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda p: p.__setitem__((1, 0, 0), np.nan), r"poses\[1\]: holds NaN or Inf"),
        (lambda p: p.__setitem__((2, 0, 0), 1.5), r"poses\[2\]: rotation is not orthonormal"),
        (lambda p: p.__setitem__((0, 3, 0), 0.2), r"poses\[0\]: last row must be"),
        (
            lambda p: p.__setitem__((1, slice(0, 3), 0), -p[1, :3, 0]),
            r"poses\[1\]: rotation has determinant",
        ),
    ],
)
def test_bad_poses_are_refused_naming_the_view(mutate, message: str) -> None:
    poses = POSES.copy()
    mutate(poses)
    with pytest.raises(GeometryError, match=message):
        to_world_to_camera(poses, "world_to_camera")


def test_pose_shape_and_options_are_checked() -> None:
    with pytest.raises(GeometryError, match=r"poses: expected shape \[V, 4, 4\], got \[3, 3, 4\]"):
        validate_poses(np.zeros((3, 3, 4)))
    with pytest.raises(GeometryError, match="pose_convention: must be one of"):
        to_world_to_camera(POSES, "extrinsics")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="axes: must be one of"):
        to_world_to_camera(POSES, "world_to_camera", axes="unity")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="unit_scale: must be a finite number > 0"):
        to_world_to_camera(POSES, "world_to_camera", unit_scale=0.0)
    with pytest.raises(GeometryError, match=r"need \[V >= 2, 4, 4\]"):
        ref_from_source(POSES[:1])


def test_a_slightly_non_orthonormal_rotation_is_inverted_exactly() -> None:
    poses = POSES.astype(np.float32).astype(np.float64)  # orthonormal only to ~1e-7
    poses[:, :3, 3] *= 1000
    np.testing.assert_allclose(
        invert_rigid(poses) @ poses, np.broadcast_to(np.eye(4), poses.shape), atol=1e-12
    )


def test_intrinsics_shared_or_per_view() -> None:
    assert as_per_view_intrinsics(K, 3).shape == (3, 3, 3)
    per_view = np.stack([K, K * [[2], [2], [1]]])
    np.testing.assert_array_equal(as_per_view_intrinsics(per_view, 2), per_view)
    with pytest.raises(GeometryError, match="intrinsics: got 2 matrices for 3 views"):
        as_per_view_intrinsics(per_view, 3)
    with pytest.raises(GeometryError, match=r"intrinsics: expected shape \[3, 3\] or \[3, 3, 3\]"):
        as_per_view_intrinsics(np.zeros((4, 4)), 3)


@pytest.mark.parametrize(
    ("k", "message"),
    [
        (
            [[-500, 0, 320], [0, 500, 240], [0, 0, 1]],
            r"intrinsics\[1\]: focal lengths must be > 0, got fx=-500",
        ),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 0]], r"intrinsics\[1\]: not a pinhole matrix"),
        ([[500, 0, np.inf], [0, 500, 240], [0, 0, 1]], r"intrinsics\[1\]: holds NaN or Inf"),
    ],
)
def test_bad_intrinsics_are_refused_naming_the_view(k, message: str) -> None:
    with pytest.raises(GeometryError, match=message):
        validate_intrinsics(np.stack([K, np.asarray(k, dtype=float)]))


def test_a_principal_point_outside_its_image_is_reported() -> None:
    """ScanNet's colour intrinsics (a 1296x968 camera) given for a 640x480 reference are named;
    a principal point on the image's outer edge, or inside, is not."""
    colour = np.array([[1170.19, 0, 647.75], [0, 1170.19, 483.75], [0, 0, 1]])
    edge = K.copy()
    edge[:2, 2] = [639.5, -0.5]
    k = np.stack([K, edge, colour])
    (warning,) = principal_point_warnings(k, [(480, 640)] * 3)
    assert warning.startswith(
        "intrinsics[2]: principal point (647.75, 483.75) lies outside the references[1] image "
        "(640x480): intrinsics of another image size?"
    )
    assert principal_point_warnings(k, [(480, 640), (480, 640), (968, 1296)]) == []


def test_resizing_scales_rows_per_axis() -> None:
    scaled = scale_intrinsics(K, (480, 640), (240, 160))
    np.testing.assert_allclose(scaled, [[125, 0, 80], [0, 255, 120], [0, 0, 1]])
    validate_intrinsics(scaled[None])


def test_sampling_grids_follow_the_release_conventions() -> None:
    """Identity pose: each pixel samples itself (align_corners normalisation, K divided by the
    stride); a point exactly on the last column is inside (the float64 rule); a reference that
    looks away sees every hypothesis as outside, even where its projection lands in the image."""
    from mvs2d_contract.sampling import epipolar_sampling

    k = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    views = np.repeat(k[None, None], 3, axis=1)  # [1, 3, 3, 3]
    turned = np.diag([-1.0, 1.0, -1.0, 1.0])  # 180 degrees about y: points are behind it
    transforms = np.stack([np.eye(4), turned])[None]
    grid, outside = epipolar_sampling(views, transforms, np.array([5.0, 2.0]), 8, (96, 128))
    assert grid.shape == (1, 2, 2, 12, 16, 2) and grid.dtype == np.float32
    assert outside.shape == (1, 2, 2, 12, 16) and outside.dtype == bool
    xs = np.arange(16) / 7.5 - 1
    np.testing.assert_allclose(grid[0, 0, 1, 3, :, 0], xs, atol=1e-6)
    assert grid[0, 0, 0, 11, 15].tolist() == [1.0, 1.0] and not outside[0, 0].any()
    assert outside[0, 1].all()


def test_pose_noise_moves_references_by_exactly_what_is_asked() -> None:
    from model_export.data.pose_noise import perturb_references
    from mvs2d_contract import validate_poses

    rng = np.random.default_rng(0)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[1:, :3, 3] = [[0.1, 0, 0], [0, 0.2, 0.1]]
    noisy = perturb_references(poses, 1.0, 0.02, rng)
    validate_poses(noisy)
    np.testing.assert_array_equal(noisy[0], poses[0])
    for view in (1, 2):
        relative = noisy[view, :3, :3] @ poses[view, :3, :3].T
        angle = np.degrees(np.arccos((np.trace(relative) - 1) / 2))
        centre = lambda p: -p[:3, :3].T @ p[:3, 3]  # noqa: E731
        moved = np.linalg.norm(centre(noisy[view]) - centre(poses[view]))
        assert abs(angle - 1.0) < 1e-6 and abs(moved - 0.02) < 1e-9


def test_a_band_lies_across_the_epipolar_line_by_its_offsets_in_cells() -> None:
    """Each band sample is its hypothesis' point on the line moved by c feature cells along the
    line's normal (the direction towards far depths turned by +90 degrees); the sample at 0 is
    the line's own grid, and the outside mask is the line's."""
    from model_export.export import random_inputs
    from mvs2d_contract.sampling import epipolar_sampling

    _, _, k, transforms = random_inputs(2, 192, 256, seed=5)
    hypotheses = 1.0 / np.linspace(1 / 10.1, 1 / 0.3, 32)
    offsets = (-1.5, 0.0, 1.0)
    line, line_outside = epipolar_sampling(k, transforms, hypotheses, 8, (192, 256))
    band, outside = epipolar_sampling(k, transforms, hypotheses, 8, (192, 256), offsets)
    assert band.shape == (1, 2, 96, 24, 32, 2) and outside.shape == (1, 2, 32, 24, 32)
    np.testing.assert_array_equal(band[:, :, 1::3], line)
    np.testing.assert_array_equal(outside, line_outside)

    cells = lambda g: (g.astype(np.float64) + 1) * np.array([31, 23]) / 2  # noqa: E731
    points = cells(band).reshape(1, 2, 32, 3, 24, 32, 2)
    far, near = points[:, :, 0, 1], points[:, :, -1, 1]
    towards_far = far - near
    towards_far /= np.linalg.norm(towards_far, axis=-1, keepdims=True)
    normal = np.stack([-towards_far[..., 1], towards_far[..., 0]], axis=-1)
    inside = (np.abs(band.reshape(points.shape)) <= 1).all(-1).all(3)  # [1, 2, 32, 24, 32]
    inside &= inside[:, :, :1] & inside[:, :, -1:]  # the line's direction is known there
    assert inside.mean() > 0.2
    for index, offset in enumerate(offsets):
        moved = points[:, :, :, index] - points[:, :, :, 1]
        expected = offset * np.broadcast_to(normal[:, :, None], moved.shape)
        np.testing.assert_allclose(moved[inside], expected[inside], atol=1e-4)


def test_a_line_without_direction_gets_the_vertical_normal() -> None:
    """No baseline: every hypothesis lands on the same point, the line has no direction, and the
    band is laid out along y (the module's rule), c cells from the point."""
    from mvs2d_contract.sampling import epipolar_sampling

    k = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    views = np.repeat(k[None, None], 2, axis=1)
    grid, _ = epipolar_sampling(
        views, np.eye(4)[None, None], np.array([5.0, 2.0]), 8, (96, 128), (-1.0, 0.0, 2.0)
    )
    cells = (grid[0, 0, :3, 5, 7].astype(np.float64) + 1) * np.array([15, 11]) / 2
    np.testing.assert_allclose(cells, [[7, 4], [7, 5], [7, 7]], atol=1e-5)
