"""``POST /depth``: parse, validate, queue for inference, answer in the negotiated format."""

import time
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.openapi import DEPTH_REQUEST, DEPTH_RESPONSES
from service.parsing import parse_depth_request
from service.pipeline import estimate
from service.responses import choose_format, depth_answer
from service.state import ServiceState, service_state

router = APIRouter()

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
    state.require_ready()
    started = time.perf_counter()
    options, source, references = await parse_depth_request(request, state.settings)
    output_format = choose_format(format, options.format, request.headers.get("accept"))
    result = await estimate(state, request, options, source, references, started)
    if result is None:
        return Response(status_code=CLIENT_CLOSED_REQUEST)  # nobody reads it
    return await run_in_threadpool(
        depth_answer,
        state.engine,
        result.maps,
        options,
        output_format,
        result.warnings,
        request.scope["state"]["request_id"],
        result.encode_started,
    )
