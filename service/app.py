"""The FastAPI app: assembles settings, the engine, the queue, middleware, errors and routes."""

import logging
import threading
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service import problems
from service.engine import DepthEngine
from service.middleware import RequestContext
from service.observability import Metrics
from service.queue import InferenceQueue
from service.routes import depth, inference_protocol, operations
from service.settings import Settings
from service.state import ServiceState

log = logging.getLogger("mvs2d.service")
ROUTERS = (depth.router, operations.router, inference_protocol.router)


def create_app(
    settings: Settings, engine: DepthEngine, stop: Callable[[], None] = lambda: None
) -> FastAPI:
    """The app serving ``engine`` (loaded; it is warmed up here, off the event loop) with
    ``settings``. ``stop()`` asks the server to shut down; it is called when the warm-up fails
    (``app.state.service.warm_up_error`` then says why)."""
    state = ServiceState(settings, engine, Metrics())
    path = engine.choice.path
    state.metrics.execution.labels(path.provider, path.precision).set(1)
    state.metrics.watch(engine.reference_cache)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        state.queue = InferenceQueue(
            engine,
            settings.queue_size,
            settings.max_batch,
            settings.max_wait_ms / 1000,
            on_batch=state.metrics.batch_size.observe,
            on_drop=lambda reason: state.metrics.dropped.labels(reason).inc(),
        )
        state.queue.start()
        threading.Thread(target=_warm_up, args=(state, stop), daemon=True).start()
        yield
        await state.queue.stop()

    app = FastAPI(
        title="mvs2d",
        version="0.1.0",
        lifespan=lifespan,
        description=(
            "Metric depth for one source image from reference views with known cameras (MVS2D). "
            "Errors are application/problem+json."
        ),
    )
    app.state.service = state
    for router in ROUTERS:
        app.include_router(router)
    routes = frozenset(route.path for router in ROUTERS for route in router.routes)
    app.add_middleware(
        RequestContext, routes=routes, max_body_bytes=settings.max_body_bytes, metrics=state.metrics
    )
    problems.install(app)
    return app


def _warm_up(state: ServiceState, stop: Callable[[], None]) -> None:
    """Warm the engine up off the event loop, then mark the service ready; if the warm-up
    inference fails, record why and ``stop()`` the server (it would never become ready)."""
    try:
        state.engine.warm_up()
    except Exception as err:
        state.warm_up_error = f"{type(err).__name__}: {str(err).strip()}"
        log.exception(
            "warm-up inference failed; stopping",
            extra={"fields": {"model": state.engine.model_id, "execution": state.engine.path_name}},
        )
        stop()
        return
    state.ready = True
    log.info(
        "model ready",
        extra={
            "fields": {
                "model": state.engine.model_id,
                "execution": state.engine.path_name,
                "reason": state.engine.choice.reason,
            }
        },
    )
