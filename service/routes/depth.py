"""``POST /depth``: parse, validate, queue for inference, answer in the negotiated format."""

import time
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.engine import DepthQuery
from service.openapi import DEPTH_REQUEST, DEPTH_RESPONSES
from service.parsing import camera_arrays, decode_views, parse_depth_request
from service.problems import busy, timed_out
from service.queue import ClientDisconnected, QueueFull
from service.responses import choose_format, depth_answer
from service.state import ServiceState, service_state

router = APIRouter()
STAGES = ("queue", "preprocess", "geometry", "inference", "postprocess")

CLIENT_CLOSED_REQUEST = 499
"""Logged (never received) when the client hung up before its answer: nginx's convention."""


@router.post(
    "/depth",
    summary="Depth and confidence of the source image",
    openapi_extra=DEPTH_REQUEST,
    responses=DEPTH_RESPONSES,
)
async def depth(
    request: Request,
    state: Annotated[ServiceState, Depends(service_state)],
    format: str | None = None,  # noqa: A002
) -> Response:
    queue = state.require_ready()
    settings, engine = state.settings, state.engine
    started = time.perf_counter()
    options, source, references = await parse_depth_request(request, settings)
    images, warnings = await run_in_threadpool(
        decode_views, source, references, settings.max_pixels
    )
    output_format = choose_format(format, options.format, request.headers.get("accept"))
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
    )
    item = await run_in_threadpool(engine.prepare, query)
    prepared = item.timings["preprocess"] + item.timings["geometry"]
    item.timings["decode"] = time.perf_counter() - started - prepared
    try:
        outputs = await queue.submit(
            item, settings.request_timeout_s, lambda: _disconnected(request)
        )
    except QueueFull:
        raise busy() from None
    except TimeoutError:
        raise timed_out(settings.request_timeout_s) from None
    except ClientDisconnected:
        return Response(status_code=CLIENT_CLOSED_REQUEST)  # nobody reads it
    encode_started = time.perf_counter()
    maps = await run_in_threadpool(engine.finish, item, outputs)
    response = await run_in_threadpool(
        depth_answer,
        engine,
        maps,
        options,
        output_format,
        warnings,
        request.scope["state"]["request_id"],
        encode_started,
    )
    for stage in STAGES:
        state.metrics.stage.labels(stage).observe(maps.timings.get(stage, 0.0))
    return response


async def _disconnected(request: Request) -> None:
    """Return once the client has closed its connection (the body is already read)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass
