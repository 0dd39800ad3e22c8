"""What the routes share: settings, the engine, its queue, metrics and readiness."""

from dataclasses import dataclass

from fastapi import Request

from service.engine import DepthEngine
from service.observability import Metrics
from service.problems import not_ready, warm_up_failed
from service.queue import InferenceQueue
from service.settings import Settings


@dataclass
class ServiceState:
    settings: Settings
    engine: DepthEngine
    metrics: Metrics
    queue: InferenceQueue | None = None
    """Started by the app's lifespan (it needs the running event loop)."""
    ready: bool = False
    """The engine is warmed up."""
    warm_up_error: str | None = None
    """Why the warm-up inference failed: the server is stopping (``mvs2d-serve`` exits 2)."""

    def require_ready(self) -> InferenceQueue:
        """The queue, or 503 while the model is still warming up (or its warm-up failed)."""
        if self.warm_up_error is not None:
            raise warm_up_failed(self.warm_up_error)
        if not self.ready or self.queue is None:
            raise not_ready()
        return self.queue


def service_state(request: Request) -> ServiceState:
    """FastAPI dependency: the app's :class:`ServiceState`."""
    return request.app.state.service
