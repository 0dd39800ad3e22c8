"""The model's default working resolution, chosen by measurement and recorded in the file.

``mvs2d-export --working-resolutions 192x256,288x384,...`` measures each candidate on the path
the service's ``auto`` takes for this model here: AbsRel on rendered validation scenes (and real
frames when given) rendered at that size, and the latency of a 640x480 request with 2
references through ``service.engine.DepthEngine`` (resizing, grids, inference, resizing back):
the fastest of :data:`LATENCY_REPEATS` calls, the request's own cost on this CPU, which other
load on a shared machine only adds to (the median is recorded beside it). The default is the
candidate with the best mean AbsRel among those within :data:`MAX_LATENCY_S`; when none is, the
fastest. The service sizes requests that name no
``working_resolution`` by its pixel count (``ModelMetadata.default_resolution``).
"""

import datetime
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from model_export.evaluation import evaluate, onnx_predictor
from model_export.export import random_inputs
from model_export.validation import cpu_model, rendered_validation, write_metadata
from mvs2d_contract.onnx_io import read_metadata
from service.engine import DepthEngine, DepthQuery, EngineOptions

MAX_LATENCY_S = 0.25
"""Latency budget of the default: a 640x480 request with 2 references, on this machine."""
LATENCY_REFERENCES = 2
LATENCY_REPEATS = 9
"""Timed calls per candidate; the fastest is the candidate's latency, the median is recorded
beside it."""
NEAR_LIMIT = 0.1
"""A latency within this share of :data:`MAX_LATENCY_S` is near the limit: on a shared machine
another run may land on the other side (one model's 288x384 took 0.2501 s in an export a minute
after a training run ended and 0.210 s in the next), and the export says so."""


def latency_request(references: int) -> DepthQuery:
    """A 640x480 request with ``references`` references (random images, plausible cameras)."""
    source, others, k, transforms = random_inputs(references, 480, 640, seed=references)
    poses = np.concatenate([np.eye(4)[None], transforms[0].astype(np.float64)])
    images = [source[0].transpose(1, 2, 0), *(r.transpose(1, 2, 0) for r in others[0])]
    return DepthQuery(images[0], images[1:], k[0, 0], poses, "world_to_camera")


def request_seconds(engine: DepthEngine, query: DepthQuery, repeats: int) -> dict[str, float]:
    """Seconds of ``engine.estimate(query)`` over ``repeats`` calls after one warm-up call:
    {"seconds": the fastest, "median_seconds": the median}."""
    engine.estimate(query)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        engine.estimate(query)
        times.append(time.perf_counter() - started)
    return {"seconds": round(min(times), 4), "median_seconds": round(statistics.median(times), 4)}


def choose_working_resolution(
    model: Path, candidates: list[tuple[int, int]], scenes: int, frames: list[Path]
) -> dict:
    """Measure ``candidates`` (H, W) on ``model``'s auto path; the record to store.

    Args:
        scenes: rendered validation scenes per candidate; frames: ScanNet-style folders.
    Returns:
        {"chosen": [H, W], "rule", "path", "candidates": {"HxW": {"absrel", "seconds",
        "median_seconds", "data"}}, "cpu", "date"}
    """
    metadata = read_metadata(model)
    depth_range = (metadata.min_depth, metadata.max_depth)
    # Every reference computed, as for a request whose references the server has not seen.
    engine = DepthEngine(model, EngineOptions(warmup=False, reference_cache_mb=0))
    predict, _ = onnx_predictor(model, engine.choice.path)
    query = latency_request(LATENCY_REFERENCES)
    measured = {}
    for size in candidates:
        data = rendered_validation(scenes, frames, size)
        per_data = {
            name: round(evaluate(predict, samples(), size, depth_range)["abs_rel"], 5)
            for name, samples in data.items()
        }
        seconds = request_seconds(engine, replace(query, working_resolution=size), LATENCY_REPEATS)
        measured[f"{size[0]}x{size[1]}"] = {
            "absrel": round(statistics.mean(per_data.values()), 5),
            **seconds,
            "data": per_data,
        }
    chosen, rule = pick_default(measured, MAX_LATENCY_S)
    return {
        "chosen": [int(v) for v in chosen.split("x")],
        "rule": rule,
        "path": str(engine.choice.path),
        "candidates": measured,
        "cpu": cpu_model(),
        "date": datetime.date.today().isoformat(),
    }


def pick_default(measured: dict[str, dict], max_seconds: float) -> tuple[str, str]:
    """The candidate with the best ``absrel`` among those whose ``seconds`` <= ``max_seconds``
    (else the fastest), and the rule that picked it."""
    within = {name: m for name, m in measured.items() if m["seconds"] <= max_seconds}
    if within:
        rule = (
            f"best mean AbsRel with a 640x480, 2-reference request <= {max_seconds} s "
            f"(the fastest of {LATENCY_REPEATS} calls)"
        )
        return min(within, key=lambda name: within[name]["absrel"]), rule
    rule = f"none within {max_seconds} s for a 640x480, 2-reference request: the fastest"
    return min(measured, key=lambda name: measured[name]["seconds"]), rule


def near_limit(measured: dict[str, dict], max_seconds: float) -> list[str]:
    """The candidates whose ``seconds`` lie within :data:`NEAR_LIMIT` of ``max_seconds``, either
    side: those that a noisier or quieter run may put on the other side of the budget."""
    return [
        name
        for name, m in measured.items()
        if abs(m["seconds"] - max_seconds) <= NEAR_LIMIT * max_seconds
    ]


def record_working_resolution(
    model: Path, candidates: list[tuple[int, int]], scenes: int, frames: list[Path]
) -> dict:
    """Choose the default working resolution of ``model`` and write the record into it."""
    record = choose_working_resolution(model, candidates, scenes, frames)
    write_metadata(model, working_resolution=record)
    return record
