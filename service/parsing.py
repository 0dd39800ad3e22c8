"""A ``/depth`` request body, multipart or JSON, to its options and its encoded images."""

import base64
import binascii

import numpy as np
from fastapi import Request
from starlette.datastructures import UploadFile

from service.images import EncodedImage, decode, header_warnings, read_header
from service.json_text import loads_strict
from service.problems import HTTPProblem
from service.schemas import DepthJSONRequest, DepthOptions
from service.settings import Settings

MULTIPART_PARTS = {"source", "references", "metadata"}


async def parse_depth_request(
    request: Request, settings: Settings
) -> tuple[DepthOptions, bytes, list[bytes]]:
    """(options, source bytes, reference bytes) of a multipart/form-data or JSON body.

    Raises :class:`HTTPProblem` (400 malformed, 415 other media types, 422 missing parts) or
    pydantic's ``ValidationError`` for invalid options.
    """
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "application/json":
        parsed = DepthJSONRequest.model_validate(_json(await request.body(), "body", None))
        source = _base64(parsed.source, "source", None)
        references = [_base64(r, "references", i) for i, r in enumerate(parsed.references)]
        return parsed, source, references  # a DepthJSONRequest is DepthOptions plus the images
    if media == "multipart/form-data":
        return await _multipart(request, settings)
    raise HTTPProblem(
        415,
        "Unsupported media type",
        f"Content-Type {media or '(none)'}; send multipart/form-data or application/json",
    )


async def _multipart(
    request: Request, settings: Settings
) -> tuple[DepthOptions, bytes, list[bytes]]:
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
    unknown = sorted(set(form.keys()) - MULTIPART_PARTS)
    if unknown:
        raise HTTPProblem(
            422,
            "Invalid request",
            f"unknown parts {unknown}; expected source, references, metadata",
        )
    for name in ("source", "metadata"):
        if (count := len(form.getlist(name))) > 1:
            raise HTTPProblem(422, "Invalid request", f"{name}: {count} parts; send one", name)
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
        raise HTTPProblem(422, "Invalid request", "metadata: a JSON part is required", "metadata")
    text = await metadata.read() if isinstance(metadata, UploadFile) else metadata
    options = DepthOptions.model_validate(_json(text, "metadata", "metadata"))
    return options, await source.read(), [await r.read() for r in references]


def _json(text: str | bytes, where: str, field: str | None) -> object:
    try:
        return loads_strict(text)
    except ValueError as err:  # not JSON, not UTF-8, or a key given twice
        raise HTTPProblem(400, "Malformed JSON", f"{where}: {err}", field) from None


def _base64(text: str, field: str, view: int | None) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        where = field if view is None else f"{field}[{view}]"
        raise HTTPProblem(
            400, "Malformed input", f"{where}: not valid base64", field, view
        ) from None


def read_views(
    source: bytes, references: list[bytes], max_pixels: int
) -> tuple[list[np.ndarray | EncodedImage], list[str]]:
    """The views, source first, and the warnings their headers and decoding gave (an EXIF
    orientation ignored, alpha dropped).

    Every header is checked here. The source is decoded; a reference is left encoded where
    decoding has nothing to report (no alpha possible), so that the engine decodes it only when
    its keys are not cached; the others are decoded now, for their warnings.
    """
    views: list[np.ndarray | EncodedImage] = []
    warnings: list[str] = []
    for field, view, data in [("source", None, source)] + [
        ("references", i, r) for i, r in enumerate(references)
    ]:
        encoded = read_header(data, field, view, max_pixels)
        warnings += header_warnings(encoded)
        if field == "references" and not encoded.may_have_alpha:
            views.append(encoded)
            continue
        image, notes = decode(encoded)
        views.append(image)
        warnings += notes
    return views, warnings


def camera_arrays(options: DepthOptions) -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics, poses) as float64 arrays; 422 for ragged nested lists."""
    try:
        return (
            np.asarray(options.intrinsics, dtype=np.float64),
            np.asarray(options.poses, dtype=np.float64),
        )
    except ValueError as err:
        raise HTTPProblem(422, "Invalid request", f"intrinsics/poses: {err}") from None
