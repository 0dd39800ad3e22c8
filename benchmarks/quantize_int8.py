"""The int8 engine (model_export.quantize) against fp32: speed, depth change, and AbsRel on the
real ScanNet frames (which calibration never sees).

    python benchmarks/quantize_int8.py --model model.onnx [--size 192 256]

Prints fp32 vs int8 median seconds at the model's working size and at 480x640 (N = 2), the max
depth change, and AbsRel on the real frames for both. Not part of CI.
"""

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "benchmarks")]

from profile_engine import median_seconds  # noqa: E402

from model_export.metrics import depth_metrics  # noqa: E402
from model_export.quantize import quantize_int8  # noqa: E402
from mvs2d_contract import ref_from_source, scale_intrinsics  # noqa: E402
from mvs2d_contract.onnx_io import INPUTS  # noqa: E402

from fixtures import scannet_frames  # noqa: E402


def feed(
    images: np.ndarray, k: np.ndarray, world_to_camera: np.ndarray, size: tuple[int, int]
) -> dict:
    """Network inputs from [V, h, w, 3] float images, [V, 3, 3] K and [V, 4, 4] poses at ``size``."""
    resized = np.stack(
        [cv2.resize(im, size[::-1], interpolation=cv2.INTER_AREA) for im in images]
    ).transpose(0, 3, 1, 2)
    ks = np.stack([scale_intrinsics(kv, images.shape[1:3], size) for kv in k]).astype(np.float32)
    return dict(
        zip(
            INPUTS,
            (
                resized[None, 0],
                resized[None, 1:],
                ks[None],
                ref_from_source(world_to_camera).astype(np.float32)[None],
            ),
            strict=True,
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", required=True)
    parser.add_argument("--size", type=int, nargs=2, default=(192, 256))
    parser.add_argument("--calibration", type=int, default=16)
    parser.add_argument("--out", help="where to keep the int8 model")
    args = parser.parse_args()
    size = tuple(args.size)
    with tempfile.TemporaryDirectory() as folder:
        quantised = args.out or str(Path(folder) / "int8.onnx")
        quantize_int8(Path(args.model), Path(quantised), size, args.calibration)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 2
        fp32 = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
        int8 = ort.InferenceSession(quantised, options, providers=["CPUExecutionProvider"])
        frames = scannet_frames()
        for working in (size, (480, 640)):
            inputs = feed(
                frames["images"].astype(np.float32) / 255,
                np.repeat(frames["K"][None], 3, 0),
                frames["poses"],
                working,
            )
            a, b = median_seconds(fp32, inputs, 5), median_seconds(int8, inputs, 5)
            depth32 = fp32.run(["depth"], inputs)[0][0, 0]
            depth8 = int8.run(["depth"], inputs)[0][0, 0]
            gt = cv2.resize(frames["depth"], working[::-1], interpolation=cv2.INTER_NEAREST)
            m32, m8 = depth_metrics(depth32, gt, 0.3, 10.1), depth_metrics(depth8, gt, 0.3, 10.1)
            change = np.abs(depth8 - depth32)
            print(
                f"{working[0]}x{working[1]} N=2: fp32 {a:.3f} s, int8 {b:.3f} s ({a / b:.2f}x); "
                f"depth change median {np.median(change):.3f} m, max {change.max():.3f} m; "
                f"AbsRel fp32 {m32['abs_rel']:.4f}, int8 {m8['abs_rel']:.4f} "
                f"({(m8['abs_rel'] / m32['abs_rel'] - 1) * 100:+.1f}%)"
            )


if __name__ == "__main__":
    main()
