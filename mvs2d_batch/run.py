"""The Ray Data pipeline: frames -> an actor pool of onnxruntime engines (one per actor) -> the
scan's files, written atomically by the actors."""

import json
import math
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs2d_client import scan_outputs
from mvs2d_client.scene import Frame
from service.engine import DepthEngine, DepthMaps, DepthQuery, EngineOptions
from service.images import decode_image
from service.settings import Settings

MAX_PIXELS = Settings.model_fields["max_pixels"].default
"""Per image, as the service refuses larger ones."""
FRAMES_PER_BLOCK = 10
"""Frames per Ray block: a block is one task and reports when it is whole (one frame per block
cost 0.43x of a plain loop's rate in task overhead; results, and the progress bar, move by
blocks)."""


PIPELINE_DEPTH = 2
"""Frames decoded ahead of the engine, and finished frames waiting to be written, at most."""


@dataclass(frozen=True)
class RequestOptions:
    """What every frame asks of the engine besides its views: ``mvs2d-client scan``'s
    --working-resolution and --refine-rotations."""

    working_resolution: tuple[int, int] | None = None
    """(H, W) multiples of 32; None: the model's default."""
    refine_rotations: bool = False


@dataclass
class FrameJob:
    """One plan row made ready for the engine: its query, its frame and where it goes."""

    query: DepthQuery
    frame: Frame
    out: Path
    unit_scale: float
    warnings: list[str]
    """What decoding said of the images (each line names its file)."""


def read_frame(row: dict, options: RequestOptions) -> FrameJob:
    """Decode a plan row's views (source first) into an engine query asking ``options``; a bad
    image raises an ``InputError`` that names its file."""
    views = json.loads(row["views"])
    paths = views["images"]
    images, warnings = [], []
    for path in paths:
        image, said = decode_image(Path(path).read_bytes(), path, None, MAX_PIXELS)
        images.append(image)
        warnings += said
    intrinsics = np.asarray(views["intrinsics"], float)
    poses = np.asarray(views["poses"], float)
    unit_scale = float(row["unit_scale"])
    query = DepthQuery(
        images[0],
        images[1:],
        intrinsics,
        poses,
        row["pose_convention"],
        row["axes"],
        unit_scale,
        options.working_resolution,
        options.refine_rotations,
    )
    frame = Frame(row["name"], Path(paths[0]), intrinsics[0], poses[0])
    return FrameJob(query, frame, Path(row["out"]), unit_scale, warnings)


def write_frame(job: FrameJob, maps: DepthMaps, min_confidence: float) -> None:
    """The frame's files, as ``mvs2d-client scan`` writes them."""
    scan_outputs.write_frame(job.out, job.frame, maps, min_confidence, job.unit_scale)


class DepthActor:
    """One engine per actor; called with a batch of plan rows (Ray's column dict), writes each
    frame's files and answers its name, error ('' when none), warnings ('; '-joined, '' when
    none) and engine seconds.

    Within a batch the steps overlap: one thread decodes the next frames and another writes
    the finished ones while the engine runs (decoding and writing are single-threaded, and at
    the default working resolution they take longer than the inference); at most
    :data:`PIPELINE_DEPTH` frames wait on either side, so memory stays that of a few frames."""

    def __init__(
        self,
        model: str,
        threads: int,
        provider: str,
        precision: str,
        min_confidence: float,
        request: RequestOptions,
    ) -> None:
        options = EngineOptions(intra_op_threads=threads, provider=provider, precision=precision)
        self.engine = DepthEngine(Path(model), options)
        self.min_confidence, self.request = min_confidence, request
        self.reader = ThreadPoolExecutor(1, thread_name_prefix="read")
        self.writer = ThreadPoolExecutor(1, thread_name_prefix="write")

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, list]:
        rows = list(_rows(batch))
        reads = deque(
            self.reader.submit(read_frame, row, self.request) for row in rows[:PIPELINE_DEPTH]
        )
        answers: list[tuple[str | Future, str, float]] = []
        for index in range(len(rows)):
            if index + PIPELINE_DEPTH < len(rows):
                upcoming = rows[index + PIPELINE_DEPTH]
                reads.append(self.reader.submit(read_frame, upcoming, self.request))
            if index >= PIPELINE_DEPTH and isinstance(answers[-PIPELINE_DEPTH][0], Future):
                answers[-PIPELINE_DEPTH][0].exception()  # waits: few maps wait to be written
            answers.append(self._estimate(reads.popleft()))
        return {
            "name": [f"{Path(row['out']).name}/{row['name']}" for row in rows],
            "error": [_written(error) for error, _, _ in answers],
            "warnings": [warnings for _, warnings, _ in answers],
            "seconds": [seconds for _, _, seconds in answers],
        }

    def _estimate(self, read: Future) -> tuple[str | Future, str, float]:
        """One frame: its error or its write in flight, its warnings, its engine seconds."""
        try:
            job = read.result()
        except (ValueError, OSError) as err:  # InputError is a ValueError
            return str(err), "", 0.0
        started = time.perf_counter()
        try:
            maps = self.engine.estimate(job.query)
        except ValueError as err:
            return str(err), "; ".join(job.warnings), time.perf_counter() - started
        write = self.writer.submit(write_frame, job, maps, self.min_confidence)
        return write, "; ".join(job.warnings + maps.warnings), time.perf_counter() - started


def _written(write: str | Future) -> str:
    """'' once a frame's files are written, else why they are not."""
    if isinstance(write, str):
        return write
    try:
        write.result()
    except (ValueError, OSError) as err:
        return str(err)
    return ""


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
    request: RequestOptions,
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
            "request": request,
        },
        batch_size=FRAMES_PER_BLOCK,
        # a fixed pool of actors (Ray >= 2.51 deprecates `concurrency=` for this)
        compute=ray.data.ActorPoolStrategy(size=replicas),
        num_cpus=threads,
    )
    yield from results.iter_rows()
