"""``Client`` and ``AsyncClient``: the same methods, sync and async, over one connection pool.

Retries: only a 503 (waiting ``Retry-After`` when the server sends it) and a connection error
are retried, up to ``retries`` times with exponential backoff; everything else is raised at once
as a typed :mod:`mvs2d_client.errors` exception.
"""

import asyncio
import io
import itertools
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from mvs2d_client.errors import ServiceConnectionError, error_for
from mvs2d_client.png import encode_png

ImageInput = str | Path | bytes | np.ndarray
"""A path to a JPEG/PNG file, its bytes, or an [h, w, 3] uint8 RGB array."""


@dataclass
class DepthResult:
    """What ``depth`` returns; arrays are [h, w] float32 at the source image's size."""

    depth: np.ndarray
    confidence: np.ndarray
    uncertainty: np.ndarray | None
    depth_unit: str
    model_id: str
    working_resolution: tuple[int, int]
    timings_ms: dict[str, float]
    request_id: str
    warnings: list[str] = field(default_factory=list)
    rotation_corrections_deg: list[float] | None = None
    """With ``refine_rotations``: per reference, the angle its rotation was turned by."""
    depth_scale_correction: float | None = None
    """With ``refine_rotations``: the factor the server multiplied the depth by after the pass
    through the refined rotations (1 where none turned)."""


@dataclass(frozen=True)
class RetryPolicy:
    """``retries`` of 503s and connection errors, waiting ``backoff_s`` doubled per attempt (or
    the server's ``Retry-After``), at most ``max_delay_s``."""

    retries: int = 3
    backoff_s: float = 0.5
    max_delay_s: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise ValueError(f"retries must be a whole number >= 0, got {self.retries!r}")
        if not (0 <= self.backoff_s < math.inf and 0 <= self.max_delay_s < math.inf):
            raise ValueError("backoff_s and max_delay_s must be finite and >= 0")

    def delay(self, attempt: int, retry_after: str | None) -> float:
        if retry_after is not None:
            try:
                return min(float(retry_after), self.max_delay_s)
            except ValueError:
                pass
        return min(self.backoff_s * 2**attempt, self.max_delay_s)


def _checked_timeout(timeout: float | None) -> float | None:
    """A request timeout in seconds: finite and > 0, or None (wait as long as it takes)."""
    if timeout is not None and not 0 < timeout < math.inf:
        raise ValueError(f"timeout must be a finite number of seconds > 0 or None, got {timeout!r}")
    return timeout


def _image_bytes(image: ImageInput, name: str) -> tuple[str, bytes, str]:
    if isinstance(image, str | Path):
        data = Path(image).read_bytes()
    elif isinstance(image, bytes | bytearray):
        data = bytes(image)
    elif isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"{name}: arrays must be [h, w, 3] uint8 RGB, got {image.dtype} {list(image.shape)}"
            )
        data = encode_png(image)
    else:
        raise TypeError(
            f"{name}: expected a path, bytes or a numpy array, got {type(image).__name__}"
        )
    media = "image/png" if data.startswith(b"\x89PNG") else "image/jpeg"
    return f"{name}.{'png' if media == 'image/png' else 'jpg'}", data, media


def build_depth_request(
    source: ImageInput,
    references: Sequence[ImageInput],
    intrinsics: np.ndarray | Sequence,
    poses: np.ndarray | Sequence,
    pose_convention: str,
    axes: str,
    unit_scale: float,
    working_resolution: tuple[int, int] | None,
    refine_rotations: bool = False,
) -> dict:
    """httpx keyword arguments for ``POST /depth`` (multipart, npz answer)."""
    files = [("source", _image_bytes(source, "source"))]
    files += [("references", _image_bytes(r, f"reference{i}")) for i, r in enumerate(references)]
    metadata = {
        "intrinsics": np.asarray(intrinsics, dtype=float).tolist(),
        "poses": np.asarray(poses, dtype=float).tolist(),
        "pose_convention": pose_convention,
        "axes": axes,
        "unit_scale": unit_scale,
        "format": "npz",
    }
    if working_resolution is not None:
        metadata["working_resolution"] = list(working_resolution)
    if refine_rotations:
        metadata["refine_rotations"] = True
    return {"files": files, "data": {"metadata": json.dumps(metadata)}}


def parse_depth_response(response: httpx.Response) -> DepthResult:
    arrays = np.load(io.BytesIO(response.content))
    timings = {}
    for part in response.headers.get("server-timing", "").split(","):
        name, _, duration = part.strip().partition(";dur=")
        if duration:
            timings[name] = float(duration)
    height, _, width = response.headers.get("x-working-resolution", "0x0").partition("x")
    warnings = response.headers.get("x-warnings")
    corrections = response.headers.get("x-rotation-corrections-deg")
    scale = response.headers.get("x-depth-scale-correction")
    return DepthResult(
        depth=arrays["depth"],
        confidence=arrays["confidence"],
        uncertainty=arrays["uncertainty"] if "uncertainty" in arrays.files else None,
        depth_unit=response.headers.get("x-depth-unit", ""),
        model_id=response.headers.get("x-model-id", ""),
        working_resolution=(int(height), int(width)),
        timings_ms=timings,
        request_id=response.headers.get("x-request-id", ""),
        warnings=warnings.split("; ") if warnings else [],
        rotation_corrections_deg=[float(a) for a in corrections.split(",")]
        if corrections
        else None,
        depth_scale_correction=float(scale) if scale else None,
    )


def _next_step(
    policy: RetryPolicy,
    attempt: int,
    base_url: str,
    response: httpx.Response | None,
    error: httpx.TransportError | None,
) -> float | None:
    """Seconds to wait before the next try, or None when ``response`` is the answer.

    Raises the typed error for an error status, or ServiceConnectionError once retries are spent.
    """
    last = attempt >= policy.retries
    if error is not None:
        if last:
            raise ServiceConnectionError(f"cannot reach {base_url}: {error}") from error
        return policy.delay(attempt, None)
    if response.status_code == 503 and not last:
        return policy.delay(attempt, response.headers.get("retry-after"))
    _raise_for_status(response)
    return None


def _raise_for_status(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        problem = response.json()
    except ValueError:
        problem = {"title": response.reason_phrase, "detail": response.text[:500]}
    raise error_for(response.status_code, problem)


class Client:
    """Synchronous client. ``with Client("http://host:8000") as c: c.depth(...)``."""

    def __init__(
        self,
        base_url: str,
        timeout: float | None = 120.0,
        retries: int = 3,
        headers: dict[str, str] | None = None,
    ) -> None:
        self.policy = RetryPolicy(retries=retries)
        self._http = httpx.Client(
            base_url=base_url, timeout=_checked_timeout(timeout), headers=headers
        )

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, method: str, path: str, **kwargs: object) -> httpx.Response:
        for attempt in itertools.count():
            response, error = None, None
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as err:
                error = err
            wait = _next_step(self.policy, attempt, str(self._http.base_url), response, error)
            if wait is None:
                return response
            time.sleep(wait)
        raise AssertionError("unreachable")

    def depth(
        self,
        source: ImageInput,
        references: Sequence[ImageInput],
        intrinsics: np.ndarray | Sequence,
        poses: np.ndarray | Sequence,
        pose_convention: str,
        axes: str = "opencv",
        unit_scale: float = 1.0,
        working_resolution: tuple[int, int] | None = None,
        refine_rotations: bool = False,
    ) -> DepthResult:
        """Depth of ``source`` from ``references``; see the README for the conventions.
        ``refine_rotations``: for poses off by about a degree (the server refines each
        reference's rotation and runs again where one turned)."""
        request = build_depth_request(
            source,
            references,
            intrinsics,
            poses,
            pose_convention,
            axes,
            unit_scale,
            working_resolution,
            refine_rotations,
        )
        return parse_depth_response(self._send("POST", "/depth", **request))

    def model(self) -> dict:
        """The served model's metadata (``GET /v1/model``)."""
        return self._send("GET", "/v1/model").json()

    def ready(self) -> bool:
        """Whether the model is loaded and warmed up (no retries)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False


class AsyncClient:
    """The asynchronous twin of :class:`Client` (``async with AsyncClient(url) as c``)."""

    def __init__(
        self,
        base_url: str,
        timeout: float | None = 120.0,
        retries: int = 3,
        headers: dict[str, str] | None = None,
    ) -> None:
        self.policy = RetryPolicy(retries=retries)
        self._http = httpx.AsyncClient(
            base_url=base_url, timeout=_checked_timeout(timeout), headers=headers
        )

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _send(self, method: str, path: str, **kwargs: object) -> httpx.Response:
        for attempt in itertools.count():
            response, error = None, None
            try:
                response = await self._http.request(method, path, **kwargs)
            except httpx.TransportError as err:
                error = err
            wait = _next_step(self.policy, attempt, str(self._http.base_url), response, error)
            if wait is None:
                return response
            await asyncio.sleep(wait)
        raise AssertionError("unreachable")

    async def depth(
        self,
        source: ImageInput,
        references: Sequence[ImageInput],
        intrinsics: np.ndarray | Sequence,
        poses: np.ndarray | Sequence,
        pose_convention: str,
        axes: str = "opencv",
        unit_scale: float = 1.0,
        working_resolution: tuple[int, int] | None = None,
        refine_rotations: bool = False,
    ) -> DepthResult:
        request = build_depth_request(
            source,
            references,
            intrinsics,
            poses,
            pose_convention,
            axes,
            unit_scale,
            working_resolution,
            refine_rotations,
        )
        return parse_depth_response(await self._send("POST", "/depth", **request))

    async def model(self) -> dict:
        return (await self._send("GET", "/v1/model")).json()

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz")).status_code == 200
        except httpx.TransportError:
            return False
