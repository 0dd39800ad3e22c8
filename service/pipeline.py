"""One depth request through the service, whatever protocol carried it: decode the images,
prepare the network inputs, wait in the inference queue, finish the maps, record the stages."""

import time
from dataclasses import dataclass

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from service.engine import DepthMaps, DepthQuery, PreparedInput
from service.parsing import camera_arrays, read_views
from service.problems import busy, timed_out
from service.queue import ClientDisconnected, QueueFull
from service.schemas import DepthOptions
from service.state import ServiceState

STAGES = (
    "queue",
    "preprocess",
    "geometry",
    "reference_keys",
    "inference",
    "refine",
    "postprocess",
)


@dataclass
class Estimate:
    """The maps, the warnings (decoding's, then the engine's), and when encoding started."""

    maps: DepthMaps
    warnings: list[str]
    encode_started: float


async def estimate(
    state: ServiceState,
    request: Request,
    options: DepthOptions,
    source: bytes,
    references: list[bytes],
    started: float,
) -> Estimate | None:
    """Run one request (``started``: when its parsing began); None when the client hung up
    while it waited. Raises the service's problems (503 busy or timed out, input errors)."""
    state.require_ready()
    settings, engine = state.settings, state.engine
    images, warnings = await run_in_threadpool(read_views, source, references, settings.max_pixels)
    intrinsics, poses = camera_arrays(options)
    query = DepthQuery(
        images[0],
        images[1:],
        intrinsics,
        poses,
        options.pose_convention,
        options.axes,
        options.unit_scale,
        options.working_resolution,
        options.refine_rotations,
    )
    item = await run_in_threadpool(engine.prepare, query)
    prepared = item.timings["preprocess"] + item.timings["geometry"]
    item.timings["decode"] = time.perf_counter() - started - prepared
    outputs = await _infer(state, request, item)
    if outputs is not None and item.cameras is not None:
        item, again = await run_in_threadpool(engine.second_pass, item, outputs)
        if again:
            outputs = await _infer(state, request, item)
    if outputs is None:
        return None
    encode_started = time.perf_counter()
    maps = await run_in_threadpool(engine.finish, item, outputs)
    for stage in STAGES:
        state.metrics.stage.labels(stage).observe(maps.timings.get(stage, 0.0))
    return Estimate(maps, warnings + maps.warnings, encode_started)


async def _infer(state: ServiceState, request: Request, item: PreparedInput) -> dict | None:
    """One pass through the inference queue; None when the client hung up while it waited."""
    timeout = state.settings.request_timeout_s
    try:
        return await state.require_ready().submit(item, timeout, lambda: _disconnected(request))
    except QueueFull:
        raise busy() from None
    except TimeoutError:
        raise timed_out(timeout) from None
    except ClientDisconnected:
        return None


async def _disconnected(request: Request) -> None:
    """Return once the client has closed its connection (the body is already read)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass
