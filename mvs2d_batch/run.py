"""The Ray Data pipeline: frames -> an actor pool of onnxruntime engines (one per actor) -> the
scan's files, written atomically by the actors."""

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mvs2d_client import scan_outputs
from mvs2d_client.scene import Frame
from service.engine import DepthEngine, DepthQuery, EngineOptions
from service.images import decode_image
from service.settings import Settings

MAX_PIXELS = Settings.model_fields["max_pixels"].default
"""Per image, as the service refuses larger ones."""
FRAMES_PER_BLOCK = 10
"""Frames per Ray block: a block is one task and reports when it is whole (one frame per block
cost 0.43x of a plain loop's rate in task overhead; results, and the progress bar, move by
blocks)."""


class DepthActor:
    """One engine per actor; called with a batch of plan rows (Ray's column dict), writes each
    frame's files and answers its name, error ('' when none) and seconds."""

    def __init__(
        self, model: str, threads: int, provider: str, precision: str, min_confidence: float
    ) -> None:
        options = EngineOptions(intra_op_threads=threads, provider=provider, precision=precision)
        self.engine = DepthEngine(Path(model), options)
        self.min_confidence = min_confidence

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, list]:
        names, errors, seconds = [], [], []
        for row in _rows(batch):
            started = time.perf_counter()
            try:
                self._one(row)
                errors.append("")
            except (ValueError, OSError) as err:  # InputError is a ValueError
                errors.append(str(err))
            names.append(f"{Path(row['out']).name}/{row['name']}")
            seconds.append(time.perf_counter() - started)
        return {"name": names, "error": errors, "seconds": seconds}

    def _one(self, row: dict) -> None:
        views = json.loads(row["views"])
        paths = views["images"]
        images = [
            decode_image(Path(p).read_bytes(), "image", i, MAX_PIXELS)[0]
            for i, p in enumerate(paths)
        ]
        intrinsics = np.asarray(views["intrinsics"], float)
        poses = np.asarray(views["poses"], float)
        query = DepthQuery(
            images[0],
            images[1:],
            intrinsics,
            poses,
            row["pose_convention"],
            row["axes"],
            float(row["unit_scale"]),
        )
        maps = self.engine.estimate(query)
        frame = Frame(row["name"], Path(paths[0]), intrinsics[0], poses[0])
        scan_outputs.write_frame(
            Path(row["out"]), frame, maps, self.min_confidence, float(row["unit_scale"])
        )


def _rows(batch: dict[str, np.ndarray]) -> Iterator[dict]:
    """Ray's column batch back to rows of plain Python values."""
    keys = list(batch)
    for values in zip(*(batch[k] for k in keys), strict=True):
        yield {
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in zip(keys, values, strict=True)
        }


def run(
    rows: list[dict],
    model: Path,
    replicas: int,
    threads: int,
    provider: str,
    precision: str,
    min_confidence: float,
) -> Iterator[dict]:
    """Each frame's result row as the pool finishes it (Ray must be initialised)."""
    import ray.data

    blocks = min(len(rows), max(2 * replicas, math.ceil(len(rows) / FRAMES_PER_BLOCK)))
    dataset = ray.data.from_items(rows, override_num_blocks=max(1, blocks))
    results = dataset.map_batches(
        DepthActor,
        fn_constructor_kwargs={
            "model": str(model),
            "threads": threads,
            "provider": provider,
            "precision": precision,
            "min_confidence": min_confidence,
        },
        batch_size=1,
        concurrency=replicas,
        num_cpus=threads,
    )
    yield from results.iter_rows()
