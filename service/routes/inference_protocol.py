"""The Open Inference Protocol (KServe v2) beside ``/depth``: the same engine, queue, limits and
errors, with the protocol's ``{"error": ...}`` bodies."""

import functools
import time
from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from mvs2d_contract import InputError
from mvs2d_contract.onnx_io import map_outputs
from service.inference_protocol import (
    HEADER_LENGTH,
    check_outputs,
    infer_response,
    parse_infer_request,
    split_body,
)
from service.openapi import PROTOCOL_ERROR, V2_INFER_REQUEST, V2_INFER_RESPONSES
from service.pipeline import estimate
from service.problems import HTTPProblem, input_problem, validation_problem
from service.routes.depth import CLIENT_CLOSED_REQUEST
from service.schemas import DepthOptions
from service.state import ServiceState, service_state

MODEL = "mvs2d"
router = APIRouter(prefix="/v2", tags=["Open Inference Protocol (KServe v2)"])
State = Annotated[ServiceState, Depends(service_state)]


def protocol_errors(
    route: Callable[..., Awaitable[Response]],
) -> Callable[..., Awaitable[Response]]:
    """Answers the service's errors as the protocol's ``{"error": "..."}`` with /depth's status."""

    @functools.wraps(route)
    async def wrapped(*args: object, **kwargs: object) -> Response:
        try:
            return await route(*args, **kwargs)
        except (HTTPProblem, InputError, ValidationError) as err:
            if isinstance(err, InputError):
                err = input_problem(err)
            elif isinstance(err, ValidationError):
                err = validation_problem(err)
            headers = {"Retry-After": str(err.retry_after)} if err.retry_after else {}
            return JSONResponse({"error": err.detail}, err.status, headers=headers)

    return wrapped


@router.get("", summary="Server metadata")
async def server_metadata(request: Request) -> dict:
    return {"name": "mvs2d", "version": request.app.version, "extensions": ["binary_tensor_data"]}


@router.get("/health/live", summary="The process is alive")
async def live() -> dict:
    return {"live": True}


@router.get("/health/ready", summary="The model is warmed up", responses={503: PROTOCOL_ERROR})
@protocol_errors
async def ready(state: State) -> dict:
    state.require_ready()
    return {"ready": True}


@router.get(f"/models/{MODEL}", summary="Model metadata: its tensors")
async def model_metadata(state: State) -> dict:
    engine = state.engine
    outputs = map_outputs("uncertainty" in engine.metadata.outputs)
    return {
        "name": MODEL,
        "versions": [engine.model_id],
        "platform": "onnxruntime_onnx",
        "inputs": [
            {"name": "source", "datatype": "BYTES", "shape": [1]},
            {"name": "references", "datatype": "BYTES", "shape": [-1]},
            {"name": "intrinsics", "datatype": "FP64", "shape": [-1, 3, 3]},
            {"name": "poses", "datatype": "FP64", "shape": [-1, 4, 4]},
        ],
        "outputs": [{"name": name, "datatype": "FP32", "shape": [-1, -1]} for name in outputs],
    }


@router.get(
    f"/models/{MODEL}/ready", summary="The model is warmed up", responses={503: PROTOCOL_ERROR}
)
@protocol_errors
async def model_ready(state: State) -> dict:
    state.require_ready()
    return {"name": MODEL, "ready": True}


@router.post(
    f"/models/{MODEL}/infer",
    summary="Depth of the source image (binary extension too)",
    responses=V2_INFER_RESPONSES,
    openapi_extra=V2_INFER_REQUEST,
)
@protocol_errors
async def infer(request: Request, state: State) -> Response:
    state.require_ready()
    started = time.perf_counter()
    header, binary = split_body(await request.body(), request.headers.get(HEADER_LENGTH))
    parsed = parse_infer_request(header, binary)
    check_outputs(parsed, state.engine.output_names)
    options = DepthOptions.model_validate(parsed.options)
    result = await estimate(state, request, options, parsed.source, parsed.references, started)
    if result is None:
        return Response(status_code=CLIENT_CLOSED_REQUEST)
    height, width = result.maps.working_resolution
    meta = {
        "model_name": MODEL,
        "model_version": state.engine.model_id,
        "parameters": {
            "depth_unit": "m"
            if options.unit_scale == 1
            else f"caller unit ({options.unit_scale:g} m)",
            "working_resolution": f"{height}x{width}",
            "warnings": "; ".join(result.warnings),
        },
    }
    if result.maps.rotation_corrections_deg is not None:
        meta["parameters"]["rotation_corrections_deg"] = ",".join(
            f"{a:.4f}" for a in result.maps.rotation_corrections_deg
        )
        meta["parameters"]["depth_scale_correction"] = round(result.maps.depth_scale_correction, 4)
    body, header_length = await run_in_threadpool(infer_response, parsed, result.maps, meta)
    if header_length is None:
        return Response(body, media_type="application/json")
    return Response(
        body, media_type="application/octet-stream", headers={HEADER_LENGTH: str(header_length)}
    )
