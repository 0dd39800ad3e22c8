"""The renderer: deterministic, exact depth, photo-consistent views, held-out test seeds."""

from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.data.render import cast_rays
from model_export.data.synthetic import (
    TEST_SEED_BASE,
    Framing,
    SampleCache,
    SyntheticDataset,
    draw_scene,
    fill_cache,
    render_sample,
    renderer_fingerprint,
)
from model_export.epipolar import warp_references
from mvs2d_contract import invert_rigid, ref_from_source

SIZE = (48, 64)


def test_same_seed_same_sample() -> None:
    a, b, c = render_sample(7, size=SIZE), render_sample(7, size=SIZE), render_sample(8, size=SIZE)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["images"], c["images"])


def test_a_scene_with_no_room_for_the_cameras_is_redrawn() -> None:
    """Seed 290 draws a room where no camera group fits; it once hung the training run."""
    sample = render_sample(290, size=SIZE)
    assert sample["images"].shape == (3, 3, *SIZE)
    assert torch.equal(render_sample(290, size=SIZE)["images"], sample["images"])


def test_test_split_is_disjoint_from_training() -> None:
    test = SyntheticDataset("test", 5)
    assert min(test.distinct_seeds) == TEST_SEED_BASE
    with pytest.raises(ValueError, match="reach the test split"):
        SyntheticDataset("train", 10, offset=TEST_SEED_BASE - 5)


@pytest.mark.parametrize("seed", [3, 4, 11, 12])
def test_depth_is_exact_across_views(seed: int) -> None:
    """Lift source pixels to 3-D with the rendered depth; a ray from each reference camera to the
    point hits a surface exactly there or (occluded) nearer; beyond only for rays grazing a
    silhouette, which float32 rounding can slip past."""
    sample = render_sample(seed, size=SIZE)
    scene, _ = draw_scene(seed, size=SIZE)
    k = sample["intrinsics"][0].double()
    e = sample["world_to_camera"].double()
    depth = sample["depths"][0].double()
    v, u = torch.meshgrid(torch.arange(SIZE[0]), torch.arange(SIZE[1]), indexing="ij")
    pixels = torch.stack([u.flatten(), v.flatten(), torch.ones(u.numel())], -1).double()
    camera_points = (pixels @ torch.linalg.inv(k).T) * depth.flatten()[:, None]
    c2w = torch.from_numpy(invert_rigid(e[0].numpy()))
    world = camera_points @ c2w[:3, :3].T + c2w[:3, 3]
    for view in range(1, e.shape[0]):
        centre = torch.from_numpy(invert_rigid(e[view].numpy()))[:3, 3]
        rays = world - centre
        hits = cast_rays(scene, centre.float().expand(len(rays), 3), rays.float())
        assert (hits.t > 1 + 1e-4).float().mean() < 0.005
        assert ((hits.t - 1).abs() < 1e-4).float().mean() > 0.5  # most points are visible


def test_views_are_photo_consistent() -> None:
    """Warping bare references into the source with the true depth reproduces it (up to texture
    interpolation; medians, since occluded pixels cannot match), far better than a constant-depth
    guess."""
    errors, controls = [], []
    for seed in (1, 2, 5):
        sample = render_sample(seed, size=(96, 128), with_camera_effects=False)
        relative = torch.from_numpy(ref_from_source(sample["world_to_camera"].numpy())).float()
        k = sample["intrinsics"]
        for depth, out in ((sample["depths"][0], errors), (torch.full((96, 128), 3.0), controls)):
            warped, outside = warp_references(
                sample["images"][None, 1:], k[None], relative[None], depth[None, None]
            )
            warped, inside = warped[0], ~outside[0]
            error = (warped - sample["images"][:1]).abs().mean(1)
            out.append(error[inside].median().item())
    assert np.mean(errors) < 0.01
    assert np.mean(errors) < 0.3 * np.mean(controls)


def test_a_scene_pool_repeats_its_seeds() -> None:
    dataset = SyntheticDataset("train", 10, size=SIZE, offset=100, scene_pool=4)
    assert [dataset.seed(i) for i in range(10)] == [100, 101, 102, 103] * 2 + [100, 101]
    assert list(dataset.distinct_seeds) == [100, 101, 102, 103]
    with pytest.raises(IndexError, match="sample 10 of a dataset of 10"):
        dataset[10]
    with pytest.raises(ValueError, match="scene_pool must be >= 0"):
        SyntheticDataset("train", 10, scene_pool=-1)


def test_the_cache_returns_exact_renders_and_reads_what_it_holds(tmp_path) -> None:
    cache = SampleCache(tmp_path)
    dataset = SyntheticDataset("train", 3, size=SIZE, offset=5, scene_pool=2, cache=cache)
    assert fill_cache([dataset], workers=2) == 2
    assert fill_cache([dataset], workers=2) == 0  # nothing left to render
    for index in range(3):
        cached, rendered = dataset[index], render_sample(dataset.seed(index), size=SIZE)
        for key in rendered:
            assert torch.equal(cached[key], rendered[key]), key
    # a cached file is read, not rendered again: a changed file comes back changed
    path = cache.path(5, 3, Framing(SIZE))
    assert path.parent.name == f"3v_48x64_{renderer_fingerprint()}"  # other code, other folder
    altered = torch.load(path, weights_only=True)
    altered["images"] = torch.zeros_like(altered["images"])
    torch.save(altered, path)
    assert float(dataset[0]["images"].abs().max()) == 0.0
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.parametrize("focal_range", [None, (0.55, 1.25)])
def test_a_window_of_a_large_camera_is_that_crop_of_its_frame(focal_range) -> None:
    """The crop/intrinsics consistency of scale-robust training: a 64x96 window of a 128x160
    camera renders exactly the pixels of the whole 128x160 frame at the window's origin, with
    the principal point shifted by that origin (same scene, same cameras), whatever the lens."""
    from model_export.data.synthetic import window_origin

    seed, window, full = 11, (64, 96), (128, 160)
    lens = {"with_camera_effects": False, "focal_range": focal_range}
    whole = render_sample(seed, size=full, **lens)
    crop = render_sample(seed, size=window, full_size=full, **lens)
    y, x = window_origin(seed, Framing(window, full, focal_range))
    assert crop["window"].tolist() == [y, x, *full] and (y, x) != (0, 0)
    torch.testing.assert_close(
        crop["depths"],
        whole["depths"][:, y : y + window[0], x : x + window[1]],
        atol=1e-4,
        rtol=1e-5,
    )
    torch.testing.assert_close(
        crop["images"],
        whole["images"][..., y : y + window[0], x : x + window[1]],
        atol=2e-3,
        rtol=0,
    )
    shifted = whole["intrinsics"].clone()
    shifted[:, 0, 2] -= x
    shifted[:, 1, 2] -= y
    torch.testing.assert_close(crop["intrinsics"], shifted)
    assert torch.equal(crop["world_to_camera"], whole["world_to_camera"])


def test_steps_cycle_through_framings_and_the_pool_renders_each_once(tmp_path) -> None:

    framings = (Framing((64, 64)), Framing((64, 64), (128, 128)))
    dataset = SyntheticDataset(
        "train",
        8,
        2,
        (64, 64),
        offset=5,
        scene_pool=2,
        framings=framings,
        batch_size=2,
        cache=SampleCache(tmp_path),
    )
    assert [str(dataset.framing(i)) for i in range(8)] == ["64x64"] * 2 + ["64x64@128x128"] * 2 + [
        "64x64"
    ] * 2 + ["64x64@128x128"] * 2
    assert dataset.distinct_renders() == {
        (5, framings[0]),
        (6, framings[0]),
        (5, framings[1]),
        (6, framings[1]),
    }
    assert dataset[2]["window"][2:].tolist() == [128, 128]
    names = {p.parent.name.split("_")[1:3] == ["64x64", "of"] for p in tmp_path.rglob("*.pt")}
    assert names == {True}


def test_the_fingerprint_covers_every_module_the_renderer_imports() -> None:
    """The cache's fingerprint hashes RENDERER_MODULES only (so that other modules of the
    package can change without a pool being rendered again): every module of the package that
    those import must be among them."""
    import ast

    from model_export.data.synthetic import RENDERER_MODULES

    package = Path(__file__).resolve().parents[1] / "model_export" / "data"
    for name in RENDERER_MODULES:
        tree = ast.parse((package / name).read_text())
        imported = {
            node.module.rsplit(".", 1)[1] + ".py"
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom)
            and (node.module or "").startswith("model_export.data.")
        }
        assert imported <= set(RENDERER_MODULES), (name, imported - set(RENDERER_MODULES))


def test_a_focal_range_sets_the_lens_and_nothing_else() -> None:
    """Focal lengths fall in the framing's range (x the camera's width; the default lens is
    0.81-0.99 x); the scene and the poses are those of the default lens (one draw apart)."""
    wide = Framing.parse("64x96_f0.5-0.6")
    assert (wide.size, wide.focal_range, str(wide)) == ((64, 96), (0.5, 0.6), "64x96_f0.5-0.6")
    focals = []
    for seed in range(6):
        lens = render_sample(seed, size=(64, 96), focal_range=wide.focal_range)
        default = render_sample(seed, size=(64, 96))
        assert torch.equal(lens["world_to_camera"], default["world_to_camera"])
        focals.append((lens["intrinsics"][0, 0, 0] / 96, default["intrinsics"][0, 0, 0] / 96))
    assert all(0.5 <= wide_f <= 0.6 and 0.81 <= default_f <= 0.99 for wide_f, default_f in focals)
    with pytest.raises(ValueError, match="must be 0 < low <= high"):
        Framing.parse("64x96_f0.9-0.5")


def _optical_axes(world_to_camera: torch.Tensor) -> np.ndarray:
    """[V, 3] unit viewing directions in the world (OpenCV: the camera's +z)."""
    return world_to_camera[:, 2, :3].numpy()


def test_a_pan_turns_the_references_and_keeps_the_source() -> None:
    """With ``_pan5`` the references look the source's way turned by at most 5 degrees (by
    default they converge on the point the source looks at: further); the scene, the source
    camera and its render are those of the default framing."""
    panned = Framing.parse("48x64@96x128_f0.7-0.9_pan5")
    assert (panned.full_size, panned.focal_range, panned.pan_degrees) == ((96, 128), (0.7, 0.9), 5)
    assert str(panned) == "48x64@96x128_f0.7-0.9_pan5"
    largest_turn = {"default": 0.0, "pan": 0.0}
    for seed in range(6):
        pan = render_sample(seed, size=SIZE, with_camera_effects=False, pan_degrees=5)
        default = render_sample(seed, size=SIZE, with_camera_effects=False)
        assert torch.equal(pan["world_to_camera"][0], default["world_to_camera"][0])
        assert torch.equal(pan["images"][0], default["images"][0])
        assert torch.equal(pan["depths"][0], default["depths"][0])
        for name, sample in (("pan", pan), ("default", default)):
            axes = _optical_axes(sample["world_to_camera"])
            turns = np.degrees(np.arccos(np.clip(axes[1:] @ axes[0], -1, 1)))
            largest_turn[name] = max(largest_turn[name], float(turns.max()))
    assert 2 < largest_turn["pan"] <= 5 + 1e-6 < largest_turn["default"], largest_turn


def _seen_by_every_reference(sample: dict[str, torch.Tensor]) -> float:
    """Fraction of the source's pixels with depth that land inside every reference's image."""
    depth = sample["depths"][0].double()
    height, width = depth.shape
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pixels = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1).double()
    k = sample["intrinsics"][0].double()
    points = torch.linalg.inv(k) @ pixels * depth.reshape(1, -1)
    seen = depth.reshape(-1) > 0
    for relative in torch.from_numpy(ref_from_source(sample["world_to_camera"].numpy())):
        camera = relative[:3, :3] @ points + relative[:3, 3:]
        u, v, z = k @ camera
        seen &= (z > 0) & (u / z >= -0.5) & (u / z <= width - 0.5) & (v / z >= -0.5)
        seen &= v / z <= height - 0.5
    return float(seen.sum() / (depth > 0).sum())


def test_panned_references_see_less_of_the_source() -> None:
    seeds = range(12)
    default = np.mean([_seen_by_every_reference(render_sample(s, size=SIZE)) for s in seeds])
    panned = np.mean(
        [_seen_by_every_reference(render_sample(s, size=SIZE, pan_degrees=15)) for s in seeds]
    )
    assert panned < default - 0.1, (panned, default)


@pytest.mark.parametrize("text", ["48x64_pan16", "48x64_pan-1", "48x64_panx"])
def test_a_pan_outside_what_the_cameras_allow_is_refused(text: str) -> None:
    with pytest.raises(ValueError, match="pan|framing"):
        Framing.parse(text)
