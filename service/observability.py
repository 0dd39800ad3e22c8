"""Prometheus metrics, structured logs and request ids."""

import json
import logging
import sys
import time
import uuid

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from service.reference_cache import ReferenceKeyCache

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2, 4, 8, 16, 32)


class Metrics:
    """One registry per app, so several apps (tests) never share counters."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "mvs2d_requests",
            "HTTP requests by route and status",
            ["route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "mvs2d_request_seconds",
            "End-to-end request latency",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.stage = Histogram(
            "mvs2d_stage_seconds",
            "Time per stage of /depth: queue, preprocess, geometry, reference_keys, inference, postprocess",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "mvs2d_batch_size",
            "Requests per session call",
            buckets=(1, 2, 3, 4, 6, 8, 12, 16),
            registry=self.registry,
        )
        self.dropped = Counter(
            "mvs2d_dropped_requests",
            "Requests never inferred because their caller stopped waiting, by reason: timeout, "
            "disconnected (the client hung up) or cancelled (the server is stopping)",
            ["reason"],
            registry=self.registry,
        )
        self.execution = Gauge(
            "mvs2d_execution_path",
            "1 for the provider and precision serving the model (chosen by --provider/--precision)",
            ["provider", "precision"],
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "mvs2d_queue_depth", "Requests waiting for inference", registry=self.registry
        )

    def watch(self, cache: ReferenceKeyCache) -> None:
        """Report ``cache``'s counts and size at every scrape."""
        self.registry.register(ReferenceCacheCollector(cache))


class ReferenceCacheCollector(Collector):
    """``mvs2d_reference_keys_total{source="cache"|"computed"}`` and the cache's bytes."""

    def __init__(self, cache: ReferenceKeyCache) -> None:
        self.cache = cache

    def collect(self):
        keys = CounterMetricFamily(
            "mvs2d_reference_keys",
            "Reference images' keys, by where they came from: cache (reused) or computed",
            labels=["source"],
        )
        keys.add_metric(["cache"], self.cache.hits)
        keys.add_metric(["computed"], self.cache.computed)
        yield keys
        yield GaugeMetricFamily(
            "mvs2d_reference_cache_bytes",
            f"Bytes of reference keys held (bound {self.cache.max_bytes})",
            value=self.cache.bytes,
        )


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        entry.update(getattr(record, "fields", {}))
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(log_format: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(
        JsonFormatter()
        if log_format == "json"
        else logging.Formatter("%(asctime)s %(levelname)s %(message)s")
    )
    root = logging.getLogger("mvs2d")
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    root.propagate = False


def new_request_id(given: str | None) -> str:
    """The caller's X-Request-Id if it is sane, else a fresh one."""
    if given and len(given) <= 128 and given.isprintable():
        return given
    return uuid.uuid4().hex
