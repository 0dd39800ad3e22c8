"""``mvs2d-serve``: run the depth service on uvicorn."""

import argparse
import logging
import sys
from pathlib import Path

import uvicorn

from mvs2d_contract.runtime import PathUnavailable
from service.app import create_app
from service.engine import DepthEngine, EngineOptions
from service.observability import configure_logging
from service.settings import PRECISION_CHOICES, PROVIDER_CHOICES, Settings

log = logging.getLogger("mvs2d.service")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mvs2d-serve",
        description="Serve MVS2D depth over HTTP. Every setting is also MVS2D_<NAME>.",
    )
    parser.add_argument("--host", help="default 127.0.0.1 (MVS2D_HOST)")
    parser.add_argument("--port", type=int, help="default 8000 (MVS2D_PORT)")
    parser.add_argument(
        "--model", type=Path, help="ONNX model (MVS2D_MODEL; default: the bundled one)"
    )
    parser.add_argument(
        "--threads", type=int, help="onnxruntime threads, 0 = one per core (MVS2D_THREADS)"
    )
    parser.add_argument(
        "--provider",
        choices=PROVIDER_CHOICES,
        help="execution provider; default auto (MVS2D_PROVIDER)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISION_CHOICES,
        help="default auto: the fastest validated for this model on this CPU (MVS2D_PRECISION)",
    )
    parser.add_argument(
        "--cache-dir", type=Path, help="OpenVINO compiled-model cache (MVS2D_CACHE_DIR)"
    )
    parser.add_argument(
        "--reference-cache-mb",
        type=float,
        help="memory for reference keys reused across requests; default 256, 0: none kept "
        "(MVS2D_REFERENCE_CACHE_MB)",
    )
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValueError as err:
        print(f"mvs2d-serve: bad settings: {err}", file=sys.stderr)
        return 2
    configure_logging(settings.log_format)
    try:
        engine = DepthEngine(
            settings.model,
            EngineOptions(
                intra_op_threads=settings.threads,
                max_references=settings.max_references,
                warmup=False,
                provider=settings.provider,
                precision=settings.precision,
                cache_dir=str(settings.cache_dir) if settings.cache_dir else None,
                reference_cache_mb=settings.reference_cache_mb,
            ),
        )
    except PathUnavailable as err:  # asked for a provider/precision this machine cannot give
        print(f"mvs2d-serve: {err}", file=sys.stderr)
        return 2
    except Exception as err:  # a missing, corrupt or foreign model file: say so and stop
        print(f"mvs2d-serve: cannot load model {settings.model}: {err}", file=sys.stderr)
        return 2
    log.info(
        "execution path chosen",
        extra={"fields": {"execution": engine.path_name, "reason": engine.choice.reason}},
    )
    if engine.default_resolution_caveat:
        log.warning(
            engine.default_resolution_caveat, extra={"fields": {"execution": engine.path_name}}
        )
    if settings.cache_dir and engine.choice.path.provider != "openvino":
        log.warning(
            "cache_dir is not used: only the openvino provider compiles",
            extra={"fields": {"cache_dir": str(settings.cache_dir), "execution": engine.path_name}},
        )

    def stop() -> None:  # called from the warm-up thread once the server runs
        server.should_exit = True

    app = create_app(settings, engine, stop)
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host=settings.host,
            port=settings.port,
            timeout_graceful_shutdown=int(settings.drain_seconds),
            access_log=False,
        )
    )
    server.run()
    if not server.started:  # e.g. the port is taken: uvicorn logged why; 3 as uvicorn.run gives
        return 3
    if app.state.service.warm_up_error is not None:
        print(
            f"mvs2d-serve: the model's warm-up inference failed: {app.state.service.warm_up_error}",
            file=sys.stderr,
        )
        return 2
    return 0
