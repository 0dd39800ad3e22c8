"""The onnxruntime engine on the sample scene: conventions, any image size, no torch needed."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mvs2d_contract import ContractError, InputError, invert_rigid
from service.engine import DepthEngine, DepthQuery, EngineOptions

from fixtures import example_views, golden, needs_shared, sensitivity

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def engine(exported_models) -> DepthEngine:
    return DepthEngine(exported_models("scannet"), EngineOptions(intra_op_threads=2))


@pytest.fixture(scope="module")
def frames() -> dict:
    """The sample scene with world-to-camera poses (its files store camera-to-world)."""
    f = example_views()
    return {"images": f["images"], "K": f["K"], "poses": invert_rigid(f["poses"])}


def run(engine: DepthEngine, frames: dict, poses: np.ndarray, convention: str, **kwargs):
    images = frames["images"]
    return engine.estimate(
        DepthQuery(images[0], list(images[1:]), frames["K"], poses, convention, **kwargs)
    )


@needs_shared
def test_the_engine_reproduces_the_golden(official_models) -> None:
    g = golden("golden_scannet.npz")
    engine = DepthEngine(official_models("scannet"), EngineOptions(warmup=False))
    images = g["images"]
    result = engine.estimate(
        DepthQuery(
            images[0],
            list(images[1:]),
            g["K"],
            g["poses_fed"],
            "world_to_camera",
            working_resolution=(96, 128),
        )
    )
    assert (
        np.abs(result.depth - g["depth"]).max()
        <= 50 * sensitivity()["golden_scannet.npz"]["noise64_full"]
    )


def test_pose_conventions_and_axes_agree(engine: DepthEngine, frames: dict) -> None:
    w2c = frames["poses"]
    direct = run(engine, frames, w2c, "world_to_camera")
    assert direct.depth.shape == (480, 640) and direct.working_resolution == (480, 640)
    c2w = invert_rigid(w2c)
    np.testing.assert_allclose(
        run(engine, frames, c2w, "camera_to_world").depth, direct.depth, atol=1e-4
    )
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    np.testing.assert_allclose(
        run(engine, frames, c2w @ flip, "camera_to_world", axes="opengl").depth,
        direct.depth,
        atol=1e-4,
    )
    np.testing.assert_allclose(
        run(engine, frames, flip @ w2c, "world_to_camera", axes="opengl").depth,
        direct.depth,
        atol=1e-4,
    )
    wrong = run(engine, frames, w2c, "camera_to_world")
    assert np.abs(wrong.depth - direct.depth).max() > 0.05


def test_caller_units_round_trip(engine: DepthEngine, frames: dict) -> None:
    metres = run(engine, frames, frames["poses"], "world_to_camera")
    millimetres = frames["poses"].copy()
    millimetres[:, :3, 3] *= 1000
    in_mm = run(engine, frames, millimetres, "world_to_camera", unit_scale=1e-3)
    np.testing.assert_allclose(in_mm.depth, metres.depth * 1000, rtol=1e-4, atol=0.1)


def test_any_image_size_comes_back_at_that_size(engine: DepthEngine, frames: dict) -> None:
    import cv2

    images = frames["images"]
    odd = cv2.resize(images[0], (741, 500), interpolation=cv2.INTER_AREA)
    k_odd = frames["K"] * [[741 / 640], [500 / 480], [1]]
    k = np.stack([k_odd, frames["K"], frames["K"]])
    result = engine.estimate(
        DepthQuery(odd, list(images[1:]), k, frames["poses"], "world_to_camera")
    )
    assert result.depth.shape == (500, 741) and result.confidence.shape == (500, 741)
    assert result.working_resolution[0] % 32 == 0 and result.working_resolution[1] % 32 == 0
    assert np.isfinite(result.depth).all()
    assert set(result.timings) == {
        "preprocess",
        "geometry",
        "reference_keys",
        "inference",
        "postprocess",
    }


def test_bad_inputs_name_the_field(engine: DepthEngine, frames: dict) -> None:
    images, k, poses = frames["images"], frames["K"], frames["poses"]
    with pytest.raises(InputError, match=r"poses: expected one 4x4 pose per view \(3"):
        engine.estimate(DepthQuery(images[0], list(images[1:]), k, poses[:2], "world_to_camera"))
    with pytest.raises(InputError, match=r"references: this model needs at least one"):
        engine.estimate(DepthQuery(images[0], [], k, poses[:1], "world_to_camera"))
    with pytest.raises(InputError, match=r"references\[1\]: expected an \[h, w, 3\]"):
        engine.estimate(
            DepthQuery(images[0], [images[1], images[2][..., :2]], k, poses, "world_to_camera")
        )
    with pytest.raises(
        InputError, match=r"working_resolution: height 100 must be a multiple of 32"
    ):
        engine.estimate(
            DepthQuery(
                images[0],
                list(images[1:]),
                k,
                poses,
                "world_to_camera",
                working_resolution=(100, 128),
            )
        )
    bad_pose = poses.copy()
    bad_pose[2, :3, :3] *= 2
    with pytest.raises(InputError, match=r"poses\[2\]: rotation is not orthonormal"):
        engine.estimate(DepthQuery(images[0], list(images[1:]), k, bad_pose, "world_to_camera"))


def test_models_that_break_the_contract_are_refused(tmp_path: Path, exported_models) -> None:
    import onnx

    with pytest.raises(ContractError, match="does not exist"):
        DepthEngine(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x07junk")
    with pytest.raises(ContractError, match="not a loadable ONNX model"):
        DepthEngine(tmp_path / "junk.onnx")
    graph = onnx.load(str(exported_models("scannet")))
    del graph.metadata_props[:]
    onnx.save(graph, str(tmp_path / "bare.onnx"))
    with pytest.raises(ContractError, match="metadata lacks"):
        DepthEngine(tmp_path / "bare.onnx")


def test_the_engine_runs_without_torch(exported_models, frames: dict, tmp_path: Path) -> None:
    np.savez(tmp_path / "frames.npz", **{k: v for k, v in frames.items()})
    script = textwrap.dedent(
        f"""
        import importlib.abc, sys
        class NoTorch(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ImportError("torch is not installed here")
        sys.meta_path.insert(0, NoTorch())
        import numpy as np
        from service.engine import DepthEngine, DepthQuery
        f = np.load({str(tmp_path / "frames.npz")!r})
        engine = DepthEngine({str(exported_models("scannet"))!r})
        images = f["images"]
        r = engine.estimate(DepthQuery(images[0], list(images[1:]), f["K"], f["poses"], "world_to_camera"))
        assert "torch" not in sys.modules
        print("depth", r.depth.shape, float(np.median(r.depth)))
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=dict(os.environ),
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "depth (480, 640)" in done.stdout


def test_a_band_model_serves_what_its_network_computes(exported_models) -> None:
    """The engine builds a format-4 model's grids with its ``sampling_offsets``: on images
    already at the working resolution it answers the network's depth."""
    import torch

    from model_export.export import random_inputs

    from fixtures import deterministic_model

    source, references, k, ref_from_source = random_inputs(2, 96, 128, seed=11)
    engine = DepthEngine(exported_models("scannet_robust_band"), EngineOptions(warmup=False))
    views = [source[0], *references[0]]
    result = engine.estimate(
        DepthQuery(
            views[0].transpose(1, 2, 0),
            [view.transpose(1, 2, 0) for view in views[1:]],
            k[0, 0],
            np.concatenate([np.eye(4)[None], ref_from_source[0]]),  # the source camera is the world
            "world_to_camera",
            working_resolution=(96, 128),
        )
    )
    with torch.inference_mode():
        inputs = (source, references, k, ref_from_source)
        expected = deterministic_model("scannet_robust_band")(*map(torch.from_numpy, inputs))
    expected = expected["depth"][0, 0].numpy()
    # Deterministic weights give depths of a few hundred: the bound is relative to them.
    assert np.abs(result.depth - expected).max() <= 3e-5 * np.abs(expected).max()
