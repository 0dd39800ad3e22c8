"""``mvs2d-serve``: run the depth service on uvicorn."""

import argparse
import sys
from pathlib import Path

import uvicorn

from service.app import create_app
from service.engine import DepthEngine, EngineOptions
from service.observability import configure_logging
from service.settings import Settings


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
            ),
        )
    except Exception as err:  # a missing, corrupt or foreign model file: say so and stop
        print(f"mvs2d-serve: cannot load model {settings.model}: {err}", file=sys.stderr)
        return 2
    uvicorn.run(
        create_app(settings, engine),
        host=settings.host,
        port=settings.port,
        timeout_graceful_shutdown=int(settings.drain_seconds),
        access_log=False,
    )
    return 0
