"""Python client for the mvs2d depth service: ``Client``, ``AsyncClient`` and data helpers."""

from mvs2d_client.client import AsyncClient, Client, DepthResult
from mvs2d_client.errors import (
    APIError,
    BadRequestError,
    InvalidInputError,
    MVS2DError,
    PayloadTooLargeError,
    ServerError,
    ServiceConnectionError,
    ServiceUnavailableError,
    UnsupportedMediaTypeError,
)

__all__ = [
    "APIError",
    "AsyncClient",
    "BadRequestError",
    "Client",
    "DepthResult",
    "InvalidInputError",
    "MVS2DError",
    "PayloadTooLargeError",
    "ServerError",
    "ServiceConnectionError",
    "ServiceUnavailableError",
    "UnsupportedMediaTypeError",
]
