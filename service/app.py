"""The FastAPI app: thin handlers that parse, validate and delegate to the engine."""

import base64
import binascii
import json
import logging
import threading
import time
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from mvs2d_contract import InputError
from mvs2d_contract.onnx_io import OUTPUT_MEANINGS
from service import encoding
from service.batching import InferenceQueue, QueueFull
from service.engine import DepthEngine, EngineOptions
from service.images import ImageTooLarge, MalformedImage, UnsupportedImage, decode_image
from service.observability import Metrics, new_request_id
from service.schemas import DepthJSONRequest, DepthJSONResponse, DepthOptions, ModelInfo, Problem
from service.settings import Settings

log = logging.getLogger("mvs2d.service")

NPZ_MEDIA_TYPE = "application/x-npz"
PROBLEM_MEDIA_TYPE = "application/problem+json"
ACCEPTED = {"application/json": "json", NPZ_MEDIA_TYPE: "npz", "image/png": "png"}


class HTTPProblem(Exception):
    def __init__(
        self,
        status: int,
        title: str,
        detail: str,
        field: str | None = None,
        view: int | None = None,
        retry_after: int | None = None,
    ) -> None:
        super().__init__(detail)
        self.status, self.title, self.detail = status, title, detail
        self.field, self.view, self.retry_after = field, view, retry_after


def problem_response(problem: HTTPProblem, request_id: str | None) -> JSONResponse:
    body = Problem(
        title=problem.title,
        status=problem.status,
        detail=problem.detail,
        field=problem.field,
        view=problem.view,
        request_id=request_id,
    )
    headers = {"Retry-After": str(problem.retry_after)} if problem.retry_after else {}
    return JSONResponse(
        body.model_dump(exclude_none=True),
        problem.status,
        headers=headers,
        media_type=PROBLEM_MEDIA_TYPE,
    )


def _input_problem(err: InputError) -> HTTPProblem:
    status = {ImageTooLarge: 413, UnsupportedImage: 415, MalformedImage: 400}.get(type(err), 422)
    titles = {
        400: "Malformed input",
        413: "Too large",
        415: "Unsupported media type",
        422: "Invalid input",
    }
    return HTTPProblem(status, titles[status], str(err), err.field, err.view)


def _validation_problem(err: ValidationError) -> HTTPProblem:
    first = err.errors()[0]
    where = "".join(
        f"[{part}]" if isinstance(part, int) else f".{part}" for part in first["loc"]
    ).lstrip(".")
    detail = f"{where or 'body'}: {first['msg']}"
    if len(err.errors()) > 1:
        detail += f" (and {len(err.errors()) - 1} more)"
    field = next((str(p) for p in first["loc"] if isinstance(p, str)), None)
    return HTTPProblem(422, "Invalid request", detail, field)


class RequestContext:
    """ASGI middleware: request ids, the body size limit, timing, logs and request metrics."""

    def __init__(self, app, settings: Settings, metrics: Metrics) -> None:
        self.app, self.settings, self.metrics = app, settings, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        request_id = new_request_id(headers.get("x-request-id"))
        scope.setdefault("state", {})["request_id"] = request_id
        started, status = time.perf_counter(), 500
        route = scope["path"] if scope["path"] in ROUTES else "other"

        async def send_with_id(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", []).append((b"x-request-id", request_id.encode()))
            await send(message)

        limit = self.settings.max_body_bytes
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            problem = HTTPProblem(413, "Too large", f"body of {length} bytes; at most {limit}")
            await problem_response(problem, request_id)(scope, receive, send_with_id)
        else:
            received = 0

            async def limited_receive():
                nonlocal received
                message = await receive()
                received += len(message.get("body", b""))
                if received > limit:
                    raise HTTPProblem(413, "Too large", f"body over {limit} bytes")
                return message

            await self.app(scope, limited_receive, send_with_id)
        elapsed = time.perf_counter() - started
        self.metrics.requests.labels(route, str(status)).inc()
        self.metrics.latency.labels(route).observe(elapsed)
        log.info(
            "request",
            extra={
                "fields": {
                    "request_id": request_id,
                    "method": scope["method"],
                    "path": scope["path"],
                    "status": status,
                    "duration_ms": round(elapsed * 1000, 2),
                }
            },
        )


ROUTES = ("/depth", "/healthz", "/readyz", "/v1/model", "/metrics")


def create_app(settings: Settings, engine: DepthEngine | None = None) -> FastAPI:
    """The app for ``settings``; ``engine`` may be given already loaded (it is warmed up here)."""
    metrics = Metrics()
    state: dict = {"ready": False}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loaded = engine or DepthEngine(
            settings.model,
            EngineOptions(
                intra_op_threads=settings.threads,
                max_references=settings.max_references,
                warmup=False,
            ),
        )
        state["engine"] = loaded
        queue = InferenceQueue(
            loaded,
            settings.queue_size,
            settings.max_batch,
            settings.max_wait_ms / 1000,
            on_batch=metrics.batch_size.observe,
        )
        state["queue"] = queue
        queue.start()
        warm = threading.Thread(target=_warm_up, args=(loaded, state), daemon=True)
        warm.start()
        yield
        await queue.stop()

    app = FastAPI(
        title="mvs2d",
        version="0.1.0",
        lifespan=lifespan,
        description=(
            "Metric depth for one source image from reference views with known cameras (MVS2D). "
            "Errors are application/problem+json."
        ),
    )
    app.add_middleware(RequestContext, settings=settings, metrics=metrics)

    @app.exception_handler(HTTPProblem)
    async def on_problem(request: Request, err: HTTPProblem):
        return problem_response(err, request.scope["state"].get("request_id"))

    @app.get("/healthz", summary="The process is alive")
    async def healthz() -> dict[str, str]:
        return {"status": "alive"}

    @app.get(
        "/readyz",
        summary="The model is loaded and warmed up",
        responses={503: {"model": Problem, "content": {PROBLEM_MEDIA_TYPE: {}}}},
    )
    async def readyz() -> dict[str, str]:
        _require_ready(state)
        return {"status": "ready"}

    @app.get("/v1/model", response_model=ModelInfo, summary="What the served model is")
    async def model_info() -> ModelInfo:
        e: DepthEngine = state["engine"]
        m = e.metadata
        return ModelInfo(
            id=e.model_id,
            variant=m.variant,
            attention_layers=list(m.attention_layers),
            depth_range=[m.min_depth, m.max_depth],
            depth_unit=m.depth_unit,
            num_hypotheses=m.num_hypotheses,
            trained_views=m.trained_views,
            training_resolution=list(m.training_resolution),
            training_data=m.training_data,
            weights=m.weights,
            outputs={k: OUTPUT_MEANINGS[k] for k in m.outputs},
            execution_provider=e.provider,
        )

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def prometheus() -> Response:
        metrics.queue_depth.set(state["queue"].depth if "queue" in state else 0)
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.post(
        "/depth",
        summary="Depth and confidence of the source image",
        openapi_extra=DEPTH_OPENAPI,
        responses=DEPTH_RESPONSES,
    )
    async def depth(request: Request, format: str | None = None) -> Response:  # noqa: A002
        _require_ready(state)
        started = time.perf_counter()
        try:
            options, source, references = await _parse(request, settings)
            images, warnings = await run_in_threadpool(
                _decode_all, source, references, settings.max_pixels
            )
            output_format = _choose_format(format, options.format, request.headers.get("accept"))
            e: DepthEngine = state["engine"]
            item = await run_in_threadpool(
                e.prepare,
                images[0],
                images[1:],
                np.asarray(options.intrinsics, dtype=np.float64),
                np.asarray(options.poses, dtype=np.float64),
                options.pose_convention,
                options.axes,
                options.unit_scale,
                options.working_resolution,
            )
        except InputError as err:
            raise _input_problem(err) from None
        except ValidationError as err:
            raise _validation_problem(err) from None
        except ValueError as err:  # ragged nested lists from JSON
            raise HTTPProblem(422, "Invalid request", f"intrinsics/poses: {err}") from None
        item.timings["decode"] = time.perf_counter() - started - item.timings["preprocess"]
        try:
            outputs = await state["queue"].submit(item, settings.request_timeout_s)
        except QueueFull:
            raise HTTPProblem(
                503, "Busy", "the inference queue is full; retry shortly", retry_after=1
            ) from None
        except TimeoutError:
            raise HTTPProblem(
                503, "Timed out", f"no result within {settings.request_timeout_s} s", retry_after=2
            ) from None
        encode_started = time.perf_counter()
        response = await run_in_threadpool(
            _answer,
            state["engine"],
            item,
            outputs,
            options,
            output_format,
            warnings,
            request.scope["state"]["request_id"],
            encode_started,
        )
        for stage in ("queue", "preprocess", "inference", "postprocess"):
            metrics.stage.labels(stage).observe(item.timings.get(stage, 0.0))
        return response

    return app


def _warm_up(engine: DepthEngine, state: dict) -> None:
    """Warm the engine up off the event loop, then mark the app ready."""
    engine.warm_up()
    state["ready"] = True
    log.info(
        "model ready", extra={"fields": {"model": engine.model_id, "provider": engine.provider}}
    )


def _require_ready(state: dict) -> None:
    if not state["ready"]:
        raise HTTPProblem(
            503, "Not ready", "the model is still loading and warming up", retry_after=1
        )


async def _parse(request: Request, settings: Settings) -> tuple[DepthOptions, bytes, list[bytes]]:
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "application/json":
        body = await request.body()
        try:
            payload = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise HTTPProblem(400, "Malformed JSON", f"body: {err}") from None
        parsed = DepthJSONRequest.model_validate(payload)
        source = _base64(parsed.source, "source", None)
        references = [_base64(r, "references", i) for i, r in enumerate(parsed.references)]
        return parsed, source, references  # a DepthJSONRequest is DepthOptions plus the images
    if media == "multipart/form-data":
        try:
            form = await request.form(
                max_files=4 * settings.max_references + 8,
                max_fields=4,
                max_part_size=settings.max_body_bytes,
            )
        except HTTPProblem:
            raise
        except Exception as err:  # python-multipart's and starlette's parse errors
            raise HTTPProblem(400, "Malformed multipart body", f"body: {err}") from None
        unknown = sorted(set(form.keys()) - {"source", "references", "metadata"})
        if unknown:
            raise HTTPProblem(
                422,
                "Invalid request",
                f"unknown parts {unknown}; expected source, references, metadata",
            )
        source = form.get("source")
        if not isinstance(source, UploadFile):
            raise HTTPProblem(422, "Invalid request", "source: a file part is required", "source")
        references = form.getlist("references")
        if not all(isinstance(r, UploadFile) for r in references):
            raise HTTPProblem(
                422, "Invalid request", "references: every part must be a file", "references"
            )
        metadata = form.get("metadata")
        if metadata is None:
            raise HTTPProblem(
                422, "Invalid request", "metadata: a JSON part is required", "metadata"
            )
        text = await metadata.read() if isinstance(metadata, UploadFile) else metadata
        try:
            payload = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise HTTPProblem(400, "Malformed JSON", f"metadata: {err}", "metadata") from None
        options = DepthOptions.model_validate(payload)
        return options, await source.read(), [await r.read() for r in references]
    raise HTTPProblem(
        415,
        "Unsupported media type",
        f"Content-Type {media or '(none)'}; send multipart/form-data or application/json",
    )


def _base64(text: str, field: str, view: int | None) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        where = field if view is None else f"{field}[{view}]"
        raise HTTPProblem(
            400, "Malformed input", f"{where}: not valid base64", field, view
        ) from None


def _decode_all(
    source: bytes, references: list[bytes], max_pixels: int
) -> tuple[list[np.ndarray], list[str]]:
    images, warnings = [], []
    for field, view, data in [("source", None, source)] + [
        ("references", i, r) for i, r in enumerate(references)
    ]:
        image, notes = decode_image(data, field, view, max_pixels)
        images.append(image)
        warnings += notes
    return images, warnings


def _choose_format(query: str | None, metadata: str | None, accept: str | None) -> str:
    if query is not None:
        if query not in ("npz", "json", "png"):
            raise HTTPProblem(
                422, "Invalid request", f"format: must be npz, json or png, got {query!r}", "format"
            )
        return query
    if metadata is not None:
        return metadata
    for media in (accept or "").split(","):
        found = ACCEPTED.get(media.split(";")[0].strip().lower())
        if found:
            return found
    return "json"


def _answer(
    engine: DepthEngine,
    item,
    outputs,
    options: DepthOptions,
    output_format: str,
    warnings: list[str],
    request_id: str,
    encode_started: float,
) -> Response:
    result = engine.finish(item, outputs)
    timings = dict(result.timings)
    unit = "m" if options.unit_scale == 1 else f"caller unit ({options.unit_scale:g} m)"
    m = engine.metadata
    identity = {
        "id": engine.model_id,
        "variant": m.variant,
        "weights": m.weights,
        "training_data": m.training_data,
    }
    headers = {
        "X-Model-Id": engine.model_id,
        "X-Depth-Unit": unit,
        "X-Working-Resolution": f"{item.working_resolution[0]}x{item.working_resolution[1]}",
    }
    if output_format == "json":
        timings["encode"] = time.perf_counter() - encode_started
        body = DepthJSONResponse(
            depth=encoding.encode_array(result.depth),
            confidence=encoding.encode_array(result.confidence),
            uncertainty=None
            if result.uncertainty is None
            else encoding.encode_array(result.uncertainty),
            units={"depth": unit, "uncertainty": unit, "confidence": "probability mass in [0, 1]"},
            model=identity,
            working_resolution=list(item.working_resolution),
            timings_ms={k: round(v * 1000, 3) for k, v in timings.items()},
            warnings=warnings,
            request_id=request_id,
        )
        return Response(
            body.model_dump_json(exclude_none=True), media_type="application/json", headers=headers
        )
    if output_format == "npz":
        arrays = {"depth": result.depth, "confidence": result.confidence}
        if result.uncertainty is not None:
            arrays["uncertainty"] = result.uncertainty
        content, media = encoding.encode_npz(arrays), NPZ_MEDIA_TYPE
    elif options.png_output == "confidence":
        content, media = encoding.confidence_png(result.confidence), "image/png"
    else:
        content, invalid = encoding.depth_png(result.depth * options.unit_scale)
        headers["X-Depth-Unit"] = "mm (16-bit PNG, 0 = no depth)"
        headers["X-Depth-Invalid-Pixels"] = str(invalid)
        media = "image/png"
    timings["encode"] = time.perf_counter() - encode_started
    headers["Server-Timing"] = ", ".join(f"{k};dur={v * 1000:.2f}" for k, v in timings.items())
    if warnings:
        headers["X-Warnings"] = "; ".join(warnings)
    return Response(content, media_type=media, headers=headers)


_IMAGE = {"type": "string", "format": "binary", "description": "JPEG or PNG, 8- or 16-bit"}
DEPTH_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["source", "references", "metadata"],
                    "properties": {
                        "source": _IMAGE,
                        "references": {"type": "array", "items": _IMAGE},
                        "metadata": DepthOptions.model_json_schema(),
                    },
                },
                "encoding": {"metadata": {"contentType": "application/json"}},
            },
            "application/json": {
                "schema": DepthJSONRequest.model_json_schema(
                    ref_template="#/components/schemas/{model}"
                )
            },
        },
    }
}
_PROBLEM = {"model": Problem, "content": {PROBLEM_MEDIA_TYPE: {}}}
DEPTH_RESPONSES = {
    200: {
        "model": DepthJSONResponse,
        "content": {NPZ_MEDIA_TYPE: {}, "image/png": {}},
        "description": "depth and confidence at the source image's size",
    },
    400: _PROBLEM,
    413: _PROBLEM,
    415: _PROBLEM,
    422: _PROBLEM,
    503: _PROBLEM,
}
