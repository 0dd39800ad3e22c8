"""``mvs2d-batch`` (Ray Data, local) against a plain in-process loop over the same frames.

    python benchmarks/batch_throughput.py [--frames 20] [--copies 1] [--size 480x640]

A rendered scan sequence (``model_export.data.sequences``) written as a ScanNet-style folder
(``--copies`` K: K such folders, K x frames in all, to see Ray's fixed cost amortised); then,
side by side in one run: a plain loop that reads each frame's views, runs one ``DepthEngine``
(auto path, 2 threads) and writes the scan's files, one step after the other; and
``mvs2d-batch`` with one replica of 2 threads (whose actor overlaps the steps). Prints the
CPU, frames/s of each, their ratio, and Ray's own overhead (start-up and the time to the first
frame). Not part of CI.
"""

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from fusion import write_folder  # noqa: E402

from model_export.data.sequences import render_sequence  # noqa: E402
from model_export.data.synthetic import TEST_SEED_BASE  # noqa: E402
from model_export.validation import cpu_model  # noqa: E402
from mvs2d_batch.plan import plan  # noqa: E402
from mvs2d_batch.run import RequestOptions, read_frame, write_frame  # noqa: E402
from service.engine import DepthEngine, EngineOptions  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402


def loop(folders: list[Path], out: Path) -> float:
    """Seconds for a plain in-process loop over every frame: read, estimate, write, one after
    the other (the engine loaded beforehand)."""
    todo = plan(folders, out, "camera_to_world", None, None, 2)
    engine = DepthEngine(BUNDLED_MODEL, EngineOptions(intra_op_threads=2))
    started = time.perf_counter()
    for row in todo.rows:
        job = read_frame(row, RequestOptions())
        write_frame(job, engine.estimate(job.query), 0.0)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--copies", type=int, default=1)
    parser.add_argument("--size", default="480x640")
    args = parser.parse_args()
    print(f"CPU: {cpu_model()}")
    size = tuple(int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as work:
        sequence = render_sequence(TEST_SEED_BASE + 7008, args.frames, size)
        folders = [Path(work) / f"room{i}" for i in range(args.copies)]
        for folder in folders:
            write_folder(folder, sequence)
        assert cv2.imread(str(folders[0] / "rgb" / "000000.jpg")) is not None
        loop_seconds = loop(folders, Path(work) / "loop")
        command = [sys.executable, "-m", "mvs2d_batch.cli", *map(str, folders)]
        command += ["--out", str(Path(work) / "ray")]
        command += ["--pose-convention", "camera_to_world", "--replicas", "1", "--threads", "2"]
        started = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, check=True)
        batch_seconds = time.perf_counter() - started
    ray_line = next(line for line in done.stdout.splitlines() if line.startswith("Ray: "))
    to_start, to_first = (float(v) for v in re.findall(r"([0-9.]+) s to", ray_line))
    frames = args.frames * args.copies
    print(
        f"loop:        {frames / loop_seconds:.2f} frames/s ({loop_seconds:.1f} s, engine loaded before)"
    )
    print(
        f"mvs2d-batch: {frames / batch_seconds:.2f} frames/s ({batch_seconds:.1f} s, whole command)"
    )
    print(f"ratio batch/loop: {loop_seconds / batch_seconds:.2f}; {ray_line}")
    steady = (frames - 1) / (batch_seconds - to_start - to_first)  # after the first frame
    print(
        f"after Ray's start-up and the first frame (engine load): {steady:.2f} frames/s, "
        f"{steady * loop_seconds / frames:.2f}x the loop; {frames} frames"
    )


if __name__ == "__main__":
    main()
