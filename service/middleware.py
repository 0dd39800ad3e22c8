"""ASGI middleware: request ids, the body size limit, timing, logs and request metrics."""

import logging
import time

from service.observability import Metrics, new_request_id
from service.problems import HTTPProblem, problem_response

log = logging.getLogger("mvs2d.service")


class RequestContext:
    """Wraps every HTTP request: gives it an id (``X-Request-Id``, kept in ``scope["state"]``),
    refuses bodies over ``max_body_bytes`` with 413, and records latency and status per route
    (paths outside ``routes`` are counted as ``other``, so metrics stay bounded)."""

    def __init__(self, app, routes: frozenset[str], max_body_bytes: int, metrics: Metrics) -> None:
        self.app, self.routes, self.limit, self.metrics = app, routes, max_body_bytes, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        request_id = new_request_id(headers.get("x-request-id"))
        scope.setdefault("state", {})["request_id"] = request_id
        started, status = time.perf_counter(), 500
        route = scope["path"] if scope["path"] in self.routes else "other"

        async def send_with_id(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", []).append((b"x-request-id", request_id.encode()))
            await send(message)

        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > self.limit):
            problem = HTTPProblem(413, "Too large", f"body of {length} bytes; at most {self.limit}")
            await problem_response(problem, request_id)(scope, receive, send_with_id)
        else:
            received = 0

            async def limited_receive():
                nonlocal received
                message = await receive()
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise HTTPProblem(413, "Too large", f"body over {self.limit} bytes")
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
