"""Test data: the sample scene the project ships (``examples/room``), deterministic weights, and
the external fixtures (the original release's layouts and goldens, real ScanNet frames).

The external fixtures live outside the repository, at ``$MVS2D_SHARED`` (default: a ``shared``
folder beside the clone). Tests that need them carry :data:`needs_shared` and skip, saying why,
where they are absent; everything else runs on data the project makes or ships.
"""

import json
import os
import struct
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from model_export.config import get_config
from model_export.mvs2d import MVS2D
from service.engine import DepthQuery

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MVS2D_SHARED", ROOT.parent / "shared"))
OFFICIAL = SHARED / "fixtures" / "official"
SCANNET = SHARED / "fixtures" / "scannet_scene0708_00"
EXAMPLE = ROOT / "examples" / "room"

needs_shared = pytest.mark.skipif(
    not (OFFICIAL.is_dir() and SCANNET.is_dir()),
    reason=f"needs the original release's goldens and the real ScanNet frames, not at {SHARED} "
    "(set MVS2D_SHARED to the folder that holds fixtures/)",
)

GOLDEN_FILES = {
    "golden_scannet.npz": "scannet",
    "golden_scannet_1ref.npz": "scannet",
    "golden_robust.npz": "scannet_robust",
    "golden_dtu.npz": "dtu",
}


@cache
def layouts() -> dict:
    return json.loads((OFFICIAL / "layouts.json").read_text())


@cache
def sensitivity() -> dict:
    return json.loads((OFFICIAL / "sensitivity.json").read_text())


def golden(name: str) -> dict[str, np.ndarray]:
    with np.load(OFFICIAL / name) as z:
        return {k: z[k] for k in z.files}


def deterministic_official_state_dict(variant: str, gain: float = 2.2, quad: float = 1.0) -> dict:
    """The fixture README's deterministic weights for ``variant``, in the official layout.

    ``depth_values`` and ``depth_expectation_anchor`` are the model's own (1 / linspace in
    inverse depth, float64 then float32).
    """
    entries = layouts()[variant]["state_dict"]
    options = layouts()[variant]["options"]
    hypotheses = 1.0 / np.linspace(
        1 / options["max_depth"], 1 / options["min_depth"], options["nlabel"]
    )
    anchors = 1.0 / np.linspace(
        1 / options["max_depth"], 1 / options["min_depth"], options["num_depth_regressor_anchor"]
    )
    fixed = {"depth_values": hypotheses, "depth_expectation_anchor": anchors}
    entries = [(name, shape, dtype) for name, shape, dtype, _kind in entries]
    return _formula_state_dict(entries, fixed, gain, quad)


def deterministic_model(variant: str, gain: float = 2.2) -> MVS2D:
    """Our network of ``variant`` with the fixture's weight formula applied to our own parameter
    names (so it needs no external fixture), in eval mode. Its depth hypotheses and anchors are
    the network's own."""
    model = MVS2D(get_config(variant))
    own = model.state_dict()
    fixed = {name: own[name].double().numpy() for name in ("depth_hypotheses", "depth_anchors")}
    entries = [
        (name, list(t.shape), str(t.dtype).removeprefix("torch.")) for name, t in own.items()
    ]
    model.load_state_dict(_formula_state_dict(entries, fixed, gain, quad=1.0))
    return model.eval()


def _formula_state_dict(
    entries: list[tuple[str, list[int], str]],
    fixed: dict[str, np.ndarray],
    gain: float,
    quad: float,
) -> dict[str, torch.Tensor]:
    """Deterministic weights for (name, shape, numpy dtype) entries: a sine of the element index
    and the name's sorted position, scaled per kind of tensor; ``fixed`` names take given values."""
    names = sorted(name for name, *_ in entries)
    position = {name: index for index, name in enumerate(names)}
    state = {}
    for name, shape, dtype in entries:
        n = int(np.prod(shape)) if shape else 1
        ii = np.arange(n, dtype=np.int64)
        i = ii.astype(np.float64)
        base = np.sin(1.3 * i + 0.7 * position[name] + quad * ((ii * ii) % 8191).astype(np.float64))
        if name.endswith("num_batches_tracked"):
            value = np.zeros(n, dtype=np.int64)
        elif name in fixed:
            value = fixed[name]
        elif name.endswith("running_mean"):
            value = 0.05 * base
        elif name.endswith("running_var"):
            value = 1 + 0.1 * np.abs(base)
        elif len(shape) == 1 and name.endswith(".weight"):
            value = 1 + 0.1 * base
        elif name.endswith(".bias"):
            value = 0.02 * base
        elif len(shape) >= 2:
            value = base * gain / np.sqrt(np.prod(shape[1:]))
        else:
            raise AssertionError(f"no rule for {name}")
        state[name] = torch.from_numpy(value.astype(getattr(np, dtype)).reshape(shape))
    return state


def golden_inputs(g: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    """(source, references, intrinsics, ref_from_source) as the goldens were fed, batch 1."""
    from mvs2d_contract import ref_from_source

    images = torch.from_numpy(g["images"]).permute(0, 3, 1, 2).float() / 255.0  # [V, 3, H, W]
    views = images.shape[0]
    k = np.repeat(g["K"].astype(np.float32)[None], views, axis=0)
    relative = ref_from_source(g["poses_fed"].astype(np.float64))
    return (
        images[:1],
        images[1:].unsqueeze(0),
        torch.from_numpy(k).unsqueeze(0),
        torch.from_numpy(relative.astype(np.float32)).unsqueeze(0),
    )


def scannet_frames(frame_ids: tuple[int, ...] = (2, 3, 4)) -> dict[str, np.ndarray]:
    """The real ScanNet frames: ``images`` [V, 480, 640, 3] uint8 RGB, ``poses`` [V, 4, 4]
    world-to-camera (as the files store them), ``K`` [3, 3], ``depth`` [480, 640] metres of the
    first frame (0 = no depth)."""
    import cv2

    images = [
        cv2.cvtColor(cv2.imread(str(SCANNET / "rgb" / f"{i:06d}.jpg")), cv2.COLOR_BGR2RGB)
        for i in frame_ids
    ]
    poses = [np.loadtxt(SCANNET / "pose" / f"{i:06d}.txt") for i in frame_ids]
    depth_mm = cv2.imread(str(SCANNET / "depth" / f"{frame_ids[0]:06d}.png"), cv2.IMREAD_UNCHANGED)
    return {
        "images": np.stack(images),
        "poses": np.stack(poses),
        "K": np.loadtxt(SCANNET / "intrinsics.txt"),
        "depth": depth_mm.astype(np.float64) / 1000.0,
    }


def example_query(**options: object) -> DepthQuery:
    """Depth of the sample scene's view 000000 from views 000001 and 000002, as the engine takes
    it (``options``: axes, unit_scale, working_resolution)."""
    f = example_views()
    images = list(f["images"])
    return DepthQuery(images[0], images[1:], f["K"], f["poses"], "camera_to_world", **options)


def example_views(frame_ids: tuple[int, ...] = (0, 1, 2)) -> dict[str, np.ndarray]:
    """The shipped sample scene: ``images`` [V, 480, 640, 3] uint8 RGB, ``jpegs`` (the files'
    bytes), ``poses`` [V, 4, 4] camera-to-world (as its files store them), ``K`` [3, 3],
    ``depth`` [480, 640] metres of the first frame (0 = no depth)."""
    jpegs = [(EXAMPLE / "rgb" / f"{i:06d}.jpg").read_bytes() for i in frame_ids]
    images = [
        cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        for b in jpegs
    ]
    depth_mm = cv2.imread(str(EXAMPLE / "depth" / f"{frame_ids[0]:06d}.png"), cv2.IMREAD_UNCHANGED)
    return {
        "images": np.stack(images),
        "jpegs": jpegs,
        "poses": np.stack([np.loadtxt(EXAMPLE / "pose" / f"{i:06d}.txt") for i in frame_ids]),
        "K": np.loadtxt(EXAMPLE / "intrinsics.txt"),
        "depth": depth_mm.astype(np.float64) / 1000.0,
    }


def session_feed(session, inputs: tuple) -> dict[str, np.ndarray]:
    """:func:`network_feed` for an onnxruntime ``session`` of an mvs2d model (its metadata)."""
    from mvs2d_contract.onnx_io import ModelMetadata

    return network_feed(
        ModelMetadata.from_props(dict(session.get_modelmeta().custom_metadata_map)), inputs
    )


def network_feed(metadata, inputs: tuple) -> dict[str, np.ndarray]:
    """The ONNX feed of network inputs (source, references, intrinsics, ref_from_source; arrays
    or tensors) for a model with ``metadata``: the grids built from it."""
    from mvs2d_contract.onnx_io import graph_feed

    arrays = (x.numpy() if hasattr(x, "numpy") else x for x in inputs)
    return graph_feed(metadata, *arrays)


def with_exif(jpeg: bytes, orientation: int, order: str) -> bytes:
    """``jpeg`` with an APP1 EXIF segment after its SOI marker: IFD0 holds an unrelated tag, then
    Orientation (SHORT), in byte ``order`` (``<``: "II", ``>``: "MM")."""
    mark = b"II" if order == "<" else b"MM"
    entries = struct.pack(order + "HHI4s", 0x010F, 2, 4, b"cam\x00")  # Make, ASCII
    entries += struct.pack(order + "HHIH2x", 0x0112, 3, 1, orientation)
    tiff = mark + struct.pack(order + "HI", 42, 8) + struct.pack(order + "H", 2) + entries
    tiff += struct.pack(order + "I", 0)
    body = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]
