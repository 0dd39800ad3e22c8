"""What ``refine_rotations`` costs a request: the sample room's view 0 with views 1 and 2 as
references (640x480), plain and refined, with its true poses and with the references' poses
perturbed by 1 degree / 2 cm (as ``mvs2d-eval --pose-noise 1,0.02``), side by side in one run.

    python benchmarks/refine_rotations.py [--model M.onnx] [--path auto] [--repeats 3]
        [--resolutions 288x384,480x640] [--seeds 3]

Prints the CPU first, then per working resolution and case the median seconds end to end, the
searches (``refine``: the rotations', and the depth factor's where a reference turned) and the
inference, over the repeats and seeds (after one untimed round),
and each case's ratio to the plain request, and how many requests turned a reference. Where the
poses are right the search usually turns nothing and the second pass is skipped; from twice the
model's default working resolution's pixels up (480x640 for the bundled 288x384) the first pass
and the search run at the default's size and the pass at the working resolution always follows.
Not part of CI (this machine is noisy: compare numbers within one run only).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from execution_paths import cpu_line  # noqa: E402

from model_export.data.pose_noise import perturb_references  # noqa: E402
from mvs2d_contract import invert_rigid  # noqa: E402
from service.engine import DepthEngine, DepthQuery, EngineOptions  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

EXAMPLE = ROOT / "examples" / "room"
VIEWS = (0, 1, 2)


def sample_room() -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The views' RGB uint8 images [480, 640, 3], K [3, 3] and world-to-camera poses [3, 4, 4]."""
    images = [
        cv2.cvtColor(cv2.imread(str(EXAMPLE / "rgb" / f"{i:06d}.jpg")), cv2.COLOR_BGR2RGB)
        for i in VIEWS
    ]
    poses = np.stack([np.loadtxt(EXAMPLE / "pose" / f"{i:06d}.txt") for i in VIEWS])
    return images, np.loadtxt(EXAMPLE / "intrinsics.txt"), invert_rigid(poses)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    parser.add_argument("--path", default="auto", help="provider/precision, or auto")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--resolutions", default="288x384,480x640")
    parser.add_argument("--seeds", type=int, default=3, help="pose perturbations")
    args = parser.parse_args()
    provider, _, precision = args.path.partition("/")
    options = EngineOptions(intra_op_threads=2, provider=provider, precision=precision or "auto")
    engine = DepthEngine(args.model, options)
    print(cpu_line())
    print(f"{args.model.name} on {engine.path_name}, 2 threads")
    images, k, truth = sample_room()
    noisy = [
        perturb_references(truth, 1.0, 0.02, np.random.default_rng(s)) for s in range(args.seeds)
    ]
    cases = {
        "plain": [(truth, False)],
        "refined, right poses": [(truth, True)],
        "plain, poses off": [(p, False) for p in noisy],
        "refined, poses off": [(p, True) for p in noisy],
    }
    for text in args.resolutions.split(","):
        size = tuple(int(v) for v in text.split("x"))
        times = {name: {"total": [], "refine": [], "inference": [], "turned": 0} for name in cases}
        for repeat in range(-1, args.repeats):  # -1: warm-up (a new input shape compiles)
            for name, runs in cases.items():  # interleaved, so that drift hits every case
                for poses, refine in runs:
                    query = DepthQuery(
                        images[0],
                        images[1:],
                        k,
                        poses,
                        "world_to_camera",
                        working_resolution=size,
                        refine_rotations=refine,
                    )
                    started = time.perf_counter()
                    maps = engine.estimate(query)
                    if repeat < 0:
                        continue
                    row = times[name]
                    row["total"].append(time.perf_counter() - started)
                    row["refine"].append(maps.timings.get("refine", 0.0))
                    row["inference"].append(maps.timings["inference"])
                    row["turned"] += any(a > 0 for a in maps.rotation_corrections_deg or [])
        base = statistics.median(times["plain"]["total"])
        print(f"\n{text} (640x480 request, 2 references), medians over repeats x poses:")
        print("case | end to end s | x plain | refine s | inference s | turned a reference")
        for name, row in times.items():
            total = statistics.median(row["total"])
            print(
                f"{name} | {total:.3f} | {total / base:.2f} | "
                f"{statistics.median(row['refine']):.3f} | "
                f"{statistics.median(row['inference']):.3f} | {row['turned']}/{len(row['total'])}"
            )


if __name__ == "__main__":
    main()
