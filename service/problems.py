"""The HTTP contract of errors: which exception becomes which status, as RFC 9457 problem+json.

Every error the service answers goes through :class:`HTTPProblem`; :func:`install` wires it (and
the contract's :class:`~mvs2d_contract.InputError`) to handlers, so the whole mapping is here.
"""

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from mvs2d_contract import InputError
from service.images import ImageTooLarge, MalformedImage, UnsupportedImage
from service.schemas import Problem

PROBLEM_MEDIA_TYPE = "application/problem+json"
TITLES = {
    400: "Malformed input",
    413: "Too large",
    415: "Unsupported media type",
    422: "Invalid input",
}
INPUT_ERROR_STATUS: dict[type[InputError], int] = {
    MalformedImage: 400,
    ImageTooLarge: 413,
    UnsupportedImage: 415,
}
"""Input errors that are not 422 (Unprocessable Content)."""


class HTTPProblem(Exception):
    """An error answer: ``status``, a short ``title``, a ``detail`` naming the field and the
    problem, optionally the ``field`` and ``view`` (0 = source) and a ``retry_after`` (s)."""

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


def input_problem(err: InputError) -> HTTPProblem:
    """400 (malformed image), 413 (too many pixels), 415 (not JPEG/PNG) or 422 (the rest)."""
    status = INPUT_ERROR_STATUS.get(type(err), 422)
    return HTTPProblem(status, TITLES[status], str(err), err.field, err.view)


def validation_problem(err: ValidationError) -> HTTPProblem:
    """422 naming the first invalid field of a request model (and how many more there are).
    Its place is written as ``field[i][j]``: the field as the caller spelt it (an unknown
    ``working-resolution`` too), then indices and nested field names; pydantic's names of a
    union's members further on (``list[list[float]]``, the member a value was tried as) are left
    out."""
    first = err.errors()[0]
    where = "".join(
        f"[{part}]" if isinstance(part, int) else f".{part}"
        for position, part in enumerate(first["loc"])
        if position == 0 or isinstance(part, int) or part.isidentifier()
    ).lstrip(".")
    detail = f"{where or 'body'}: {first['msg']}"
    if len(err.errors()) > 1:
        detail += f" (and {len(err.errors()) - 1} more)"
    field = next((str(p) for p in first["loc"] if isinstance(p, str)), None)
    return HTTPProblem(422, "Invalid request", detail, field)


def busy() -> HTTPProblem:
    return HTTPProblem(503, "Busy", "the inference queue is full; retry shortly", retry_after=1)


def timed_out(seconds: float) -> HTTPProblem:
    return HTTPProblem(503, "Timed out", f"no result within {seconds} s", retry_after=2)


def not_ready() -> HTTPProblem:
    return HTTPProblem(503, "Not ready", "the model is still loading and warming up", retry_after=1)


def warm_up_failed(error: str) -> HTTPProblem:
    return HTTPProblem(
        503,
        "Warm-up failed",
        f"the model's first inference failed ({error}); the server is stopping",
    )


def install(app: FastAPI) -> None:
    """Answer :class:`HTTPProblem`, :class:`InputError` and request-model errors as problems."""

    def request_id(request: Request) -> str | None:
        return request.scope.get("state", {}).get("request_id")

    @app.exception_handler(HTTPProblem)
    async def on_problem(request: Request, err: HTTPProblem) -> JSONResponse:
        return problem_response(err, request_id(request))

    @app.exception_handler(InputError)
    async def on_input_error(request: Request, err: InputError) -> JSONResponse:
        return problem_response(input_problem(err), request_id(request))

    @app.exception_handler(ValidationError)
    async def on_validation_error(request: Request, err: ValidationError) -> JSONResponse:
        return problem_response(validation_problem(err), request_id(request))
