"""The picture in docs/training.md: source, prediction, ground truth and error on the real frames.

python docs/make_figure.py CHECKPOINT SCANNET_FOLDER OUT.png

SCANNET_FOLDER: ScanNet scene0708_00 as a ScanNet-style folder (frames 000002-000004).
"""

import sys
from pathlib import Path

import cv2
import numpy as np
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model_export.checkpoint import load_checkpoint  # noqa: E402
from model_export.evaluation import network_predictor, scannet_folder  # noqa: E402
from model_export.inputs import network_inputs  # noqa: E402
from mvs2d_contract import scale_intrinsics  # noqa: E402


def colour(depth: np.ndarray, low: float, high: float) -> np.ndarray:
    scaled = (np.clip((depth - low) / (high - low), 0, 1) * 255).astype(np.uint8)
    return np.where((depth > 0)[..., None], cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS), 0)


def main() -> None:
    checkpoint, folder, out = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    model = load_checkpoint(checkpoint)
    (sample,) = scannet_folder(folder, 2, [3, 4])
    size = model.config.training_resolution
    images = F.interpolate(sample.images, size=size, mode="area")
    k = scale_intrinsics(sample.intrinsics.numpy(), (480, 640), size)
    import torch

    depth = network_predictor(model)(
        *network_inputs(
            images[None], torch.from_numpy(k).float()[None], sample.world_to_camera[None]
        )
    )[0, 0].numpy()
    depth = cv2.resize(depth, (640, 480), interpolation=cv2.INTER_NEAREST_EXACT)
    gt = sample.depth
    low, high = 0.3, float(np.percentile(gt[gt > 0], 99))
    error = np.where(gt > 0, np.abs(depth - gt) / np.maximum(gt, 1e-6), 0)
    error_image = cv2.applyColorMap(
        (np.clip(error / 0.5, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO
    )
    source = cv2.cvtColor(
        (sample.images[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2BGR
    )
    top = np.concatenate([source, colour(depth, low, high)], 1)
    bottom = np.concatenate(
        [colour(gt, low, high), np.where((gt > 0)[..., None], error_image, 0)], 1
    )
    figure = cv2.resize(np.concatenate([top, bottom], 0), (640, 480), interpolation=cv2.INTER_AREA)
    for text, x, y in (
        ("source", 8, 20),
        ("prediction", 328, 20),
        ("ground truth", 8, 260),
        ("|error| / depth (0..0.5)", 328, 260),
    ):
        cv2.putText(
            figure, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
    cv2.imwrite(out, figure)


if __name__ == "__main__":
    main()
