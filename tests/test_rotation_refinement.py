"""Each reference's rotation refined through the source's depth (``refine_rotations``): the search
recovers a known rotation error with exact depth and leaves right poses alone, and the engine's
second pass gives better depth from poses off by a degree, says by how much it turned each
reference, multiplies the depth by the factor under which the references match best (the search
for it undoes a known scale error) and says by how much, is skipped where no reference turns,
runs its first pass and search at about 288x384 for working resolutions of twice as many pixels,
and refuses a model without references."""

from collections.abc import Callable
from dataclasses import replace

import cv2
import numpy as np
import pytest

from model_export.data.pose_noise import perturb_references
from mvs2d_contract import InputError, invert_rigid, scale_intrinsics
from mvs2d_contract.rotation_refinement import (
    DEPTH_SCALES,
    MAX_CORRECTION_DEG,
    MIN_COST_DROP,
    SMALL_TURN_MIN_DROP,
    first_pass_resolution,
    refine_rotation,
    refined_depth_scale,
    refined_poses,
    rotation_matrix,
    turned,
)
from service.engine import DepthEngine, DepthMaps, DepthQuery, EngineOptions
from service.settings import BUNDLED_MODEL

from fixtures import example_views

SIZE = (240, 320)


def network_view(image: np.ndarray) -> np.ndarray:
    return cv2.resize(image, SIZE[::-1], interpolation=cv2.INTER_AREA).transpose(2, 0, 1) / 255.0


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


def test_exact_depth_recovers_a_rotation_error() -> None:
    """The sample room's true depth of view 0 and its views 1 and 2, each reference turned by 1
    degree about a different axis: the refined rotations are within 0.2 degree of the truth,
    and the true poses are not turned at all (no turn removes 5% of their cost)."""
    f = example_views((0, 1, 2))
    depth = cv2.resize(f["depth"], SIZE[::-1], interpolation=cv2.INTER_NEAREST)
    depth[depth <= 0] = 100.0  # no ground truth: far away (few such pixels)
    k = scale_intrinsics(f["K"], (480, 640), SIZE)
    world_to_camera = invert_rigid(f["poses"])
    truth = np.stack([world_to_camera[v] @ f["poses"][0] for v in (1, 2)])
    axes = np.array([[0.3, 1.0, 0.2], [1.0, -0.4, 0.5]])
    errors = np.radians(1.0) * axes / np.linalg.norm(axes, axis=1, keepdims=True)
    noisy = np.stack([turned(t, e) for t, e in zip(truth, errors, strict=True)])
    views = [network_view(image) for image in f["images"]]
    args = (views[0], views[1:], np.stack([k] * 3))
    refined, angles = refined_poses(*args, noisy, depth)
    assert max(angle_deg(r, t) for r, t in zip(refined, truth, strict=True)) < 0.2
    assert np.all(angles > 0.8) and np.all(angles <= MAX_CORRECTION_DEG)
    kept, kept_angles = refined_poses(*args, truth, depth)
    assert np.all(kept_angles == 0)
    np.testing.assert_allclose(kept, truth, atol=1e-12)


@pytest.mark.parametrize("error", [0.92, 1.0, 1.07])
def test_the_depth_scale_search_finds_how_far_off_the_depth_is(error: float) -> None:
    """The sample room's true depth of view 0 times ``error``, with true poses: the factor that
    lets its references match best undoes the error to within 1.5% (the factors' step is 4.1%);
    a depth far off beyond the factors' range gets the range's end."""
    f = example_views((0, 1, 2))
    depth = cv2.resize(f["depth"], SIZE[::-1], interpolation=cv2.INTER_NEAREST)
    depth[depth <= 0] = 100.0
    k = scale_intrinsics(f["K"], (480, 640), SIZE)
    world_to_camera = invert_rigid(f["poses"])
    truth = np.stack([world_to_camera[v] @ f["poses"][0] for v in (1, 2)])
    views = [network_view(image) for image in f["images"]]
    args = (views[0], views[1:], np.stack([k] * 3), truth)
    assert refined_depth_scale(*args, depth * error) == pytest.approx(1 / error, rel=0.015)
    assert refined_depth_scale(*args, depth * 0.7) == DEPTH_SCALES[-1]


TARGET = np.radians(0.5) * np.array([0.0, 1.0, 0.0])


def bowl(share: float, target: np.ndarray = TARGET) -> Callable[[np.ndarray], float]:
    """A cost of a pose [4, 4]: 1 at the rotation vector ``target``, ``1 / (1 - share)`` at the
    identity."""
    steepness = share / (1 - share) / float(target @ target)
    return lambda pose: (
        1 + steepness * float(np.sum((cv2.Rodrigues(pose[:3, :3])[0].ravel() - target) ** 2))
    )


def test_no_turn_that_removes_too_little_of_the_cost() -> None:
    """A cost whose minimum lies half a degree away and 2% under the given pose's cost leaves the
    pose as given; one 10% under it, the search goes there."""
    assert np.all(refine_rotation(bowl(0.02), np.eye(4)) == 0)
    np.testing.assert_allclose(refine_rotation(bowl(0.10), np.eye(4)), TARGET, atol=1e-9)


def test_a_small_turn_must_remove_more() -> None:
    """A minimum a quarter of a degree away is taken where it removes 12% of the cost, not where
    it removes 6%; one a degree away is taken at 6%."""
    quarter = np.radians(0.25) * np.array([1.0, 0.0, 0.0])
    whole = np.radians(1.0) * np.array([0.0, 0.0, 1.0])
    assert SMALL_TURN_MIN_DROP > 0.06 > MIN_COST_DROP
    assert np.all(refine_rotation(bowl(0.06, quarter), np.eye(4)) == 0)
    np.testing.assert_allclose(refine_rotation(bowl(0.12, quarter), np.eye(4)), quarter, atol=1e-9)
    np.testing.assert_allclose(refine_rotation(bowl(0.06, whole), np.eye(4)), whole, atol=1e-9)


def test_the_search_costs_each_pose_once() -> None:
    """Every move of the pattern search comes back to the pose it left; that one is not costed
    again (nor any other): each pose the cost sees is new."""
    cost, seen = bowl(0.10), []

    def counted(pose: np.ndarray) -> float:
        seen.append(np.round(pose[:3, :3], 12).tobytes())
        return cost(pose)

    np.testing.assert_allclose(refine_rotation(counted, np.eye(4)), TARGET, atol=1e-9)
    assert len(seen) == len(set(seen)) > 10


def test_a_turn_keeps_the_camera_centre() -> None:
    pose = np.eye(4)
    pose[:3, :3] = rotation_matrix([0.1, -0.2, 0.3])
    pose[:3, 3] = [0.5, -0.1, 0.2]
    moved = turned(pose, np.array([0.01, 0.02, -0.015]))
    centre = lambda t: -t[:3, :3].T @ t[:3, 3]  # noqa: E731
    np.testing.assert_allclose(centre(moved), centre(pose), atol=1e-12)


def room_query(views: dict, world_to_camera: np.ndarray, **options: object) -> DepthQuery:
    """A query for the sample room's first view (``example_views``) with the others as
    references, at ``world_to_camera`` poses."""
    images = views["images"]
    return DepthQuery(
        images[0], list(images[1:]), views["K"], world_to_camera, "world_to_camera", **options
    )


@pytest.fixture(scope="module")
def bundled() -> DepthEngine:
    return DepthEngine(BUNDLED_MODEL, EngineOptions(intra_op_threads=2, provider="cpu"))


def test_the_second_pass_mends_poses_off_by_a_degree(bundled: DepthEngine) -> None:
    """The bundled model on the sample room, its references perturbed by 1 degree and 2 cm (as
    ``mvs2d-eval --pose-noise 1,0.02`` does, six seeds): refining lowers AbsRel against the true
    depth for every seed and its mean by over half (measured: 0.120 -> 0.049; 0.087 with the
    rotations alone, without the depth's scale), and reports each reference's turn and the
    depth's factor."""
    f = example_views((0, 1, 2))
    world_to_camera = invert_rigid(f["poses"])
    gt = f["depth"]
    valid = (gt > 0.3) & (gt < 10.1)
    plain, refined = [], []
    for seed in range(6):
        noisy = perturb_references(world_to_camera, 1.0, 0.02, np.random.default_rng(seed))
        for refine, scores in ((False, plain), (True, refined)):
            maps = bundled.estimate(room_query(f, noisy, refine_rotations=refine))
            scores.append(np.mean(np.abs(maps.depth[valid] - gt[valid]) / gt[valid]))
            corrections = maps.rotation_corrections_deg
            assert (corrections is None) == (not refine)
            assert (maps.depth_scale_correction is None) == (not refine)
        assert len(corrections) == 2 and all(0 <= a <= MAX_CORRECTION_DEG for a in corrections)
        assert DEPTH_SCALES[0] <= maps.depth_scale_correction <= DEPTH_SCALES[-1]
        assert maps.timings["refine"] > 0 and "first_inference" not in maps.timings
    assert all(r < p for r, p in zip(refined, plain, strict=True)), (plain, refined)
    assert np.mean(refined) < 0.5 * np.mean(plain), (plain, refined)


def test_right_poses_run_once_and_keep_their_depth(bundled: DepthEngine) -> None:
    """With the sample room's true poses no reference is turned (measured for four choices of
    source), so the second pass is skipped: the depth is the plain request's, bit for bit, and
    ``inference`` is one pass's."""
    f = example_views((0, 1, 2))
    poses = invert_rigid(f["poses"])
    plain = bundled.estimate(room_query(f, poses))
    refined = bundled.estimate(room_query(f, poses, refine_rotations=True))
    assert refined.rotation_corrections_deg == [0.0, 0.0]
    assert refined.depth_scale_correction == 1.0
    np.testing.assert_array_equal(refined.depth, plain.depth)
    assert refined.timings["refine"] > 0 and "first_inference" not in refined.timings


def test_the_depth_is_multiplied_by_the_factor_it_reports(bundled: DepthEngine) -> None:
    """Where a reference turned, the answer is the refined pass's depth (and nothing else of it)
    times ``depth_scale_correction``: the same steps finished without the scale search give the
    depth divided by it and the same confidence."""
    f = example_views((0, 1, 2))
    noisy = perturb_references(invert_rigid(f["poses"]), 1.0, 0.02, np.random.default_rng(1))
    item = bundled.prepare(room_query(f, noisy, refine_rotations=True))
    item, again = bundled.second_pass(item, bundled.infer([item])[0])
    assert again and item.scale_search is not None
    outputs = bundled.infer([item])[0]
    scaled = bundled.finish(item, outputs)
    unscaled = bundled.finish(replace(item, scale_search=None), outputs)
    factor = scaled.depth_scale_correction
    assert factor != 1.0 and unscaled.depth_scale_correction == 1.0
    np.testing.assert_allclose(scaled.depth, unscaled.depth * factor, rtol=1e-6)
    np.testing.assert_array_equal(scaled.confidence, unscaled.confidence)


def test_the_first_pass_is_coarser_only_far_above_the_default() -> None:
    """Working resolutions of at least twice the default's pixels get a first pass of about the
    default's pixels at their own aspect; smaller ones (384x512 holds 1.8 times 288x384's) keep
    their own."""
    default = 288 * 384
    assert first_pass_resolution((480, 640), default) == (288, 384)
    assert first_pass_resolution((640, 480), default) == (384, 288)
    assert first_pass_resolution((512, 896), default) == (256, 448)
    for size in ((384, 512), (288, 384), (192, 256), (352, 608)):
        assert first_pass_resolution(size, default) == size
    assert first_pass_resolution((384, 512), 192 * 256) == (192, 256)
    assert first_pass_resolution((480, 640), 480 * 640) == (480, 640)


def test_a_fine_working_resolution_searches_at_the_default(bundled: DepthEngine) -> None:
    """At 480x640 with poses off by a degree, the references are turned exactly as a request at
    the bundled model's default, 288x384, turns them (the same first pass and search), and the
    answer is at 480x640 and
    differs from the plain one; with true poses nothing turns and the depth is the plain
    request's, bit for bit, though the final pass ran after the coarse one."""
    f = example_views((0, 1, 2))
    world_to_camera = invert_rigid(f["poses"])
    noisy = perturb_references(world_to_camera, 1.0, 0.02, np.random.default_rng(0))

    def estimate(poses: np.ndarray, size: tuple[int, int], refine: bool) -> DepthMaps:
        query = room_query(f, poses, working_resolution=size, refine_rotations=refine)
        return bundled.estimate(query)

    assert bundled.metadata.default_resolution == (288, 384)
    coarse = estimate(noisy, (288, 384), True)
    fine = estimate(noisy, (480, 640), True)
    assert max(coarse.rotation_corrections_deg) > 0.5
    assert fine.rotation_corrections_deg == coarse.rotation_corrections_deg
    assert fine.working_resolution == (480, 640)
    plain = estimate(noisy, (480, 640), False)
    assert np.abs(fine.depth - plain.depth).max() > 0.01
    right = estimate(world_to_camera, (480, 640), True)
    assert right.rotation_corrections_deg == [0.0, 0.0] and right.depth_scale_correction == 1.0
    np.testing.assert_array_equal(right.depth, estimate(world_to_camera, (480, 640), False).depth)
    assert right.timings["refine"] > 0 and "first_inference" not in right.timings


def test_a_model_without_references_refuses_to_refine(exported_models) -> None:
    engine = DepthEngine(exported_models("mono"), EngineOptions(intra_op_threads=2))
    f = example_views((0,))
    query = room_query(f, invert_rigid(f["poses"]), refine_rotations=True)
    with pytest.raises(InputError, match="refine_rotations: this model takes no references"):
        engine.estimate(query)
