"""Content negotiation and the ``/depth`` answer: JSON, npz or a 16-bit PNG, with its headers."""

import time

from fastapi.responses import Response

from service import encoding
from service.engine import DepthEngine, DepthMaps
from service.problems import HTTPProblem
from service.schemas import DepthJSONResponse, DepthOptions, ModelIdentity

NPZ_MEDIA_TYPE = "application/x-npz"
ACCEPTED = {"application/json": "json", NPZ_MEDIA_TYPE: "npz", "image/png": "png"}
"""Accept media type -> answer format."""


def choose_format(query: str | None, metadata: str | None, accept: str | None) -> str:
    """The answer format: ``?format=`` or the request's ``format`` (a 422 where both are given and
    differ), then Accept, then ``json``."""
    if query is not None:
        if query not in ("npz", "json", "png"):
            raise HTTPProblem(
                422, "Invalid request", f"format: must be npz, json or png, got {query!r}", "format"
            )
        if metadata is not None and metadata != query:
            raise HTTPProblem(
                422,
                "Invalid request",
                f"format: ?format={query} and the request's format {metadata!r} differ; give one",
                "format",
            )
        return query
    if metadata is not None:
        return metadata
    for media in (accept or "").split(","):
        found = ACCEPTED.get(media.split(";")[0].strip().lower())
        if found:
            return found
    return "json"


def depth_answer(
    engine: DepthEngine,
    maps: DepthMaps,
    options: DepthOptions,
    output_format: str,
    warnings: list[str],
    request_id: str,
    encode_started: float,
) -> Response:
    """The answer body in ``output_format`` with X-Model-Id, X-Depth-Unit,
    X-Working-Resolution, X-Rotation-Corrections-Deg and X-Depth-Scale-Correction (where
    rotations were refined) and (binary formats) Server-Timing and X-Warnings headers."""
    timings = dict(maps.timings)
    unit = "m" if options.unit_scale == 1 else f"caller unit ({options.unit_scale:g} m)"
    height, width = maps.working_resolution
    headers = {
        "X-Model-Id": engine.model_id,
        "X-Depth-Unit": unit,
        "X-Working-Resolution": f"{height}x{width}",
    }
    corrections = maps.rotation_corrections_deg
    if corrections is not None:
        headers["X-Rotation-Corrections-Deg"] = ",".join(f"{a:.4f}" for a in corrections)
        headers["X-Depth-Scale-Correction"] = f"{maps.depth_scale_correction:.4f}"
    if output_format == "json":
        m = engine.metadata
        timings["encode"] = time.perf_counter() - encode_started
        body = DepthJSONResponse(
            depth=encoding.encode_array(maps.depth),
            confidence=encoding.encode_array(maps.confidence),
            uncertainty=None
            if maps.uncertainty is None
            else encoding.encode_array(maps.uncertainty),
            units={"depth": unit, "uncertainty": unit, "confidence": "probability mass in [0, 1]"},
            model=ModelIdentity(
                id=engine.model_id,
                variant=m.variant,
                weights=m.weights,
                training_data=m.training_data,
            ),
            working_resolution=[height, width],
            rotation_corrections_deg=corrections,
            depth_scale_correction=maps.depth_scale_correction,
            timings_ms={k: round(v * 1000, 3) for k, v in timings.items()},
            warnings=warnings,
            request_id=request_id,
        )
        return Response(
            body.model_dump_json(exclude_none=True), media_type="application/json", headers=headers
        )
    if output_format == "npz":
        arrays = {"depth": maps.depth, "confidence": maps.confidence}
        if maps.uncertainty is not None:
            arrays["uncertainty"] = maps.uncertainty
        content, media = encoding.encode_npz(arrays), NPZ_MEDIA_TYPE
    elif options.png_output == "confidence":
        content, media = encoding.confidence_png(maps.confidence), "image/png"
    else:
        content, invalid = encoding.depth_png(maps.depth * options.unit_scale)
        headers["X-Depth-Unit"] = "mm (16-bit PNG, 0 = no depth)"
        headers["X-Depth-Invalid-Pixels"] = str(invalid)
        media = "image/png"
    timings["encode"] = time.perf_counter() - encode_started
    headers["Server-Timing"] = ", ".join(f"{k};dur={v * 1000:.2f}" for k, v in timings.items())
    if warnings:
        headers["X-Warnings"] = "; ".join(warnings)
    return Response(content, media_type=media, headers=headers)
