"""One hierarchy of typed errors; server errors carry the problem details."""


class MVS2DError(Exception):
    """Base of every error this package raises."""


class ServiceConnectionError(MVS2DError):
    """The service could not be reached (after the configured retries)."""


class APIError(MVS2DError):
    """The service answered with an error status; ``problem`` is its problem+json body."""

    status: int = 0

    def __init__(self, status: int, problem: dict) -> None:
        self.status = status
        self.problem = problem
        self.detail = str(problem.get("detail", ""))
        self.field = problem.get("field")
        self.view = problem.get("view")
        self.request_id = problem.get("request_id")
        super().__init__(f"{status} {problem.get('title', 'error')}: {self.detail}")


class BadRequestError(APIError):
    """400: malformed input (junk JSON, corrupt or truncated image)."""


class PayloadTooLargeError(APIError):
    """413: body or image over the server's limits."""


class UnsupportedMediaTypeError(APIError):
    """415: not JPEG/PNG, or a request content type the server does not take."""


class InvalidInputError(APIError):
    """422: invalid cameras, view counts or options; ``field`` and ``view`` say where."""


class ServiceUnavailableError(APIError):
    """503: not ready, queue full or timed out (retried before this is raised)."""


class ServerError(APIError):
    """5xx other than 503."""


BY_STATUS: dict[int, type[APIError]] = {
    400: BadRequestError,
    413: PayloadTooLargeError,
    415: UnsupportedMediaTypeError,
    422: InvalidInputError,
    503: ServiceUnavailableError,
}


def error_for(status: int, problem: dict) -> APIError:
    cls = BY_STATUS.get(status) or (ServerError if status >= 500 else APIError)
    return cls(status, problem)
