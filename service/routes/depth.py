"""``POST /depth``: parse, validate, queue for inference, answer in the negotiated format."""

import time
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.openapi import DEPTH_REQUEST, DEPTH_RESPONSES
from service.parsing import parse_depth_request
from service.pipeline import estimate
from service.problems import HTTPProblem
from service.responses import choose_format, depth_answer
from service.schemas import DepthOptions
from service.state import ServiceState, service_state

router = APIRouter()

CLIENT_CLOSED_REQUEST = 499
"""Logged (never received) when the client hung up before its answer: nginx's convention."""
QUERY_PARAMETERS = {"format"}


def check_query(request: Request) -> None:
    """422 for a query parameter ``/depth`` does not take: refused, like an unknown metadata
    field, rather than ignored (a ``?working_resolution=`` would otherwise run at the default);
    and for one given twice (the last one was taken silently)."""
    for name in QUERY_PARAMETERS:
        given = request.query_params.getlist(name)
        if len(given) > 1:
            raise HTTPProblem(
                422, "Invalid request", f"query: {name} is given {len(given)} times: {given}", name
            )
    unknown = sorted(set(request.query_params) - QUERY_PARAMETERS)
    if not unknown:
        return
    options = [name for name in unknown if name in DepthOptions.model_fields]
    hint = f"; {', '.join(options)} goes in the metadata" if options else ""
    raise HTTPProblem(
        422,
        "Invalid request",
        f"query: unknown parameters {unknown}; /depth takes only format{hint}",
        unknown[0],
    )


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
    check_query(request)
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
