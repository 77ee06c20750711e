"""Prometheus metrics through ``prometheus_client`` in its multiprocess mode, and the request middleware.

Every process of one server or worker (uvicorn's, an RQ worker's and the work horses it forks)
writes its samples to files in ``PROMETHEUS_MULTIPROC_DIR`` (a fresh temporary directory unless the
operator sets one); a scrape aggregates them with ``MultiProcessCollector``.  Several replicas or
workers on one host may share the directory, and any one of them then reports them all; across
hosts, Prometheus adds up its targets as usual.

Exposed at ``GET /metrics`` (a worker: ``planshift worker --metrics-port N``):

* ``planshift_http_request_duration_seconds`` histogram by ``method``, ``route`` (the route template,
  e.g. ``/v1/models/{model_id}``, so ids do not explode the label set) and ``status``;
* ``planshift_learn_jobs_total`` counter by ``outcome`` and ``planshift_learn_job_duration_seconds``
  (recorded where the job finishes: the server's runner or the worker);
* ``planshift_jobs`` and ``planshift_models`` gauges by ``state``, read from the database at scrape
  time (the same numbers on every replica);
* ``planshift_runner_jobs`` gauge by ``slot`` (``running``/``queued``) and the limits.

:class:`RequestMiddleware` (pure ASGI) gives each request an ``X-Request-ID``, times it, records the
histogram and writes one structured access-log line (at DEBUG for a successful poll of a job or a health
route, ``POLLED_ROUTES``; at INFO otherwise).
"""
from __future__ import annotations

import atexit
import logging
import os
import re
import secrets
import shutil
import tempfile
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

access_log = logging.getLogger("planshift.service.access")

BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
LEARN_BUCKETS = (1.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
# Routes clients poll: a successful GET of one is logged at DEBUG, not INFO -- a learn job polled every
# second wrote ~100 identical lines; its state changes are logged by the job runner (service/core.py).
POLLED_ROUTES = frozenset({"/v1/jobs/{job_id}", "/healthz", "/readyz", "/metrics"})
_DIR_ENV = "PROMETHEUS_MULTIPROC_DIR"


def ensure_multiprocess_dir() -> str:
    """The directory this process group's samples go to (made, and removed at exit, unless set)."""
    d = os.environ.get(_DIR_ENV)
    if d:
        os.makedirs(d, exist_ok=True)
        return d
    d = tempfile.mkdtemp(prefix="planshift-metrics-")
    os.environ[_DIR_ENV] = d
    owner = os.getpid()
    atexit.register(lambda: os.getpid() == owner and shutil.rmtree(d, ignore_errors=True))
    return d


class _Metrics:
    def __init__(self) -> None:
        ensure_multiprocess_dir()  # before prometheus_client is imported: it picks its value class then
        from prometheus_client import Counter, Histogram, values

        if "MultiProcess" not in getattr(values.ValueClass, "__qualname__", ""):
            raise RuntimeError("prometheus_client was imported before PROMETHEUS_MULTIPROC_DIR was set")
        self.request_duration = Histogram(
            "planshift_http_request_duration_seconds",
            "Time from request start to the end of the response body, by route template.",
            ("method", "route", "status"), buckets=BUCKETS,
        )
        self.learn_jobs = Counter("planshift_learn_jobs", "Learning jobs finished, by outcome.", ("outcome",))
        self.learn_duration = Histogram("planshift_learn_job_duration_seconds",
                                        "Wall time of learning jobs that finished.", buckets=LEARN_BUCKETS)


_metrics: _Metrics | None = None


def get() -> _Metrics:
    global _metrics
    if _metrics is None:
        _metrics = _Metrics()
    return _metrics


def learn_job_done(outcome: str, seconds: float | None) -> None:
    m = get()
    m.learn_jobs.labels(outcome).inc()
    if seconds is not None:
        m.learn_duration.observe(seconds)


def _registry() -> Any:
    from prometheus_client import CollectorRegistry
    from prometheus_client.multiprocess import MultiProcessCollector

    get()
    registry = CollectorRegistry()
    MultiProcessCollector(registry)
    return registry


class _StoreCollector:
    """Jobs and models by state, and runner occupancy, read when scraped."""

    def __init__(self, core: Any) -> None:
        self.core = core

    def collect(self) -> Any:
        from prometheus_client.core import GaugeMetricFamily

        jobs = GaugeMetricFamily("planshift_jobs", "Learning jobs in the store, by state.", labels=("state",))
        for k, v in sorted(self.core.store.job_counts().items()):
            jobs.add_metric((k,), v)
        models = GaugeMetricFamily("planshift_models", "Models in the store, by state.", labels=("state",))
        for k, v in sorted(self.core.store.model_counts().items()):
            models.add_metric((k,), v)
        runner = GaugeMetricFamily("planshift_runner_jobs", "Learning jobs running and queued, and the limits.",
                                   labels=("slot",))
        for k, v in sorted(self.core.runner_stats().items()):
            runner.add_metric((k,), v)
        return [jobs, models, runner]


def render(core: Any) -> tuple[bytes, str]:
    """The exposition text of every process in this group plus the store's gauges, and its content type."""
    from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

    registry = _registry()
    registry.register(_StoreCollector(core))
    return generate_latest(registry), CONTENT_TYPE_LATEST


def serve_worker_metrics(port: int | None) -> None:
    """A worker's /metrics on ``port`` (prometheus_client's own HTTP server, in a thread)."""
    if port is None:
        return
    from prometheus_client import start_http_server

    start_http_server(port, registry=_registry())


class RequestMiddleware:
    """Request id, latency histogram and one access-log line per HTTP request."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.histogram = get().request_duration
        # (method, route, status) -> the histogram's child: labels() validates and locks on every call
        self._children: dict[tuple[str, str, str], Any] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        incoming = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        rid = incoming if _REQUEST_ID.match(incoming) else secrets.token_hex(8)
        scope.setdefault("state", {})["request_id"] = rid
        status = [500]

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
                headers = list(message.get("headers") or [])
                headers.append((b"x-request-id", rid.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            elapsed = time.perf_counter() - start
            route = scope.get("route")
            template = getattr(route, "path", None) or "<unmatched>"
            key = (scope["method"], template, str(status[0]))
            child = self._children.get(key)
            if child is None:  # a bounded set: route templates (or <unmatched>) x methods x statuses
                child = self._children[key] = self.histogram.labels(*key)
            child.observe(elapsed)
            polled = scope["method"] in ("GET", "HEAD") and status[0] < 400 and template in POLLED_ROUTES
            access_log.log(
                logging.DEBUG if polled else logging.INFO,
                "request",
                extra={
                    "request_id": rid,
                    "method": scope["method"],
                    "path": scope["path"],
                    "route": template,
                    "status": status[0],
                    "duration_ms": round(elapsed * 1000, 3),
                    "client": (scope.get("client") or ("", 0))[0],
                },
            )


#: a plain record's own attributes: what is left of a record's ``__dict__`` is its ``extra=``
_RECORD_FIELDS = frozenset(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {
    "message", "asctime", "taskName", "color_message"}


def log_extra(record: logging.LogRecord) -> dict[str, Any]:
    """The ``extra=`` fields of a record (for the JSON formatter)."""
    return {k: v for k, v in record.__dict__.items() if k not in _RECORD_FIELDS}
