"""Render the sample scene in ``examples/room/`` with the project's own ray-caster.

    python examples/render_room.py [--seed S] [--out examples/room]

A room of the synthetic test split (a seed never drawn in training), four views at 480x640 with
the renderer's camera effects (gain, blur, noise): ``rgb/%06d.jpg``, ``depth/%06d.png`` (16-bit
millimetres, 0 = nothing hit), ``pose/%06d.txt`` (camera-to-world, OpenCV axes, metres, as
ScanNet stores them), ``intrinsics.txt`` and ``metadata.json``, a ``/depth`` request body for
source 000000 with references 000001 and 000002. Needs the ``export`` extra (torch).
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from model_export.data.synthetic import TEST_SEED_BASE, render_sample
from mvs2d_contract import invert_rigid

SEED = TEST_SEED_BASE + 5016
"""A room whose depth the bundled model gets right at its default working resolution."""
SIZE = (480, 640)
VIEWS = 4
JPEG_QUALITY = 90


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "room")
    args = parser.parse_args(argv)
    sample = render_sample(args.seed, VIEWS, SIZE)
    if int(sample["kind"]) != 0:
        parser.error(f"seed {args.seed} draws object clutter, not a room")
    for folder in ("rgb", "depth", "pose"):
        (args.out / folder).mkdir(parents=True, exist_ok=True)
    images = (sample["images"].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    millimetres = np.round(sample["depths"].numpy() * 1000).clip(0, 65535).astype(np.uint16)
    camera_to_world = invert_rigid(sample["world_to_camera"].numpy())
    for view in range(VIEWS):
        name = f"{view:06d}"
        bgr = cv2.cvtColor(images[view], cv2.COLOR_RGB2BGR)
        cv2.imwrite(
            str(args.out / "rgb" / f"{name}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        )
        cv2.imwrite(str(args.out / "depth" / f"{name}.png"), millimetres[view])
        np.savetxt(args.out / "pose" / f"{name}.txt", camera_to_world[view], fmt="%.9f")
    k = sample["intrinsics"][0].numpy().astype(np.float64)
    np.savetxt(args.out / "intrinsics.txt", k, fmt="%.6f")
    metadata = {
        "intrinsics": np.round(k, 6).tolist(),
        "poses": np.round(camera_to_world[:3], 9).tolist(),
        "pose_convention": "camera_to_world",
    }
    (args.out / "metadata.json").write_text(json.dumps(metadata, indent=1) + "\n")
    print(f"wrote {VIEWS} views of seed {args.seed} to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
