"""Prometheus metrics (text exposition format 0.0.4) without a client library, and the request middleware.

Exposed at ``GET /metrics``:

* ``planshift_http_request_duration_seconds`` histogram by ``method``, ``route`` (the route template,
  e.g. ``/v1/models/{model_id}``, so ids do not explode the label set) and ``status``;
* ``planshift_jobs`` gauge by ``state`` (from the store: queued, running, succeeded, failed, cancelled);
* ``planshift_models`` gauge by ``state``;
* ``planshift_runner_jobs`` gauge by ``slot`` (``running``/``queued``) and the runner's limits.

:class:`RequestMiddleware` (pure ASGI) gives each request an ``X-Request-ID``, times it, records the
histogram and writes one structured access-log line (at DEBUG for a successful poll of a job or a health
route, ``POLLED_ROUTES``; at INFO otherwise).
"""
from __future__ import annotations

import logging
import re
import secrets
import threading
import time
from collections.abc import Iterable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

access_log = logging.getLogger("planshift.service.access")

BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
# Routes clients poll: a successful GET of one is logged at DEBUG, not INFO -- a learn job polled every
# second wrote ~100 identical lines; its state changes are logged by the job runner (service/core.py).
POLLED_ROUTES = frozenset({"/v1/jobs/{job_id}", "/healthz", "/readyz", "/metrics"})


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(pairs: Iterable[tuple[str, str]]) -> str:
    inner = ",".join(f'{k}="{_escape(v)}"' for k, v in pairs)
    return "{" + inner + "}" if inner else ""


def _num(x: float) -> str:
    if x == float("inf"):
        return "+Inf"
    return repr(float(x)) if not float(x).is_integer() else str(int(x)) if abs(x) < 1e15 else repr(float(x))


class Histogram:
    def __init__(self, name: str, help_text: str, label_names: tuple[str, ...], buckets: tuple[float, ...] = BUCKETS):
        self.name, self.help, self.label_names, self.buckets = name, help_text, label_names, buckets
        self._lock = threading.Lock()
        self._series: dict[tuple[str, ...], list[float]] = {}  # counts per bucket + [sum, count]

    def observe(self, value: float, *labels: str) -> None:
        with self._lock:
            s = self._series.get(labels)
            if s is None:
                s = self._series[labels] = [0.0] * (len(self.buckets) + 2)
            for i, b in enumerate(self.buckets):
                if value <= b:
                    s[i] += 1
            s[-2] += value
            s[-1] += 1

    def render(self) -> list[str]:
        lines = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        with self._lock:
            items = sorted(self._series.items())
        for labels, s in items:
            base = list(zip(self.label_names, labels))
            for i, b in enumerate(self.buckets):
                lines.append(f"{self.name}_bucket{_labels(base + [('le', _num(b))])} {_num(s[i])}")
            lines.append(f"{self.name}_bucket{_labels(base + [('le', '+Inf')])} {_num(s[-1])}")
            lines.append(f"{self.name}_sum{_labels(base)} {repr(s[-2])}")
            lines.append(f"{self.name}_count{_labels(base)} {_num(s[-1])}")
        return lines


def gauge(name: str, help_text: str, series: Iterable[tuple[dict[str, str], float]]) -> list[str]:
    lines = [f"# HELP {name} {help_text}", f"# TYPE {name} gauge"]
    lines += [f"{name}{_labels(sorted(labels.items()))} {_num(v)}" for labels, v in series]
    return lines


class Metrics:
    """The process's metric registry."""

    def __init__(self) -> None:
        self.request_duration = Histogram(
            "planshift_http_request_duration_seconds",
            "Time from request start to the end of the response body, by route template.",
            ("method", "route", "status"),
        )

    def render(self, *, job_counts: dict[str, int], model_counts: dict[str, int], runner: dict[str, int]) -> str:
        lines: list[str] = []
        lines += self.request_duration.render()
        lines += gauge("planshift_jobs", "Learning jobs in the store, by state.",
                       (({"state": k}, v) for k, v in sorted(job_counts.items())))
        lines += gauge("planshift_models", "Models in the store, by state.",
                       (({"state": k}, v) for k, v in sorted(model_counts.items())))
        lines += gauge("planshift_runner_jobs", "Jobs held by this process's runner, by slot.",
                       (({"slot": k}, v) for k, v in sorted(runner.items())))
        return "\n".join(lines) + "\n"


class RequestMiddleware:
    """Request id, latency histogram and one access-log line per HTTP request."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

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
            self.metrics.request_duration.observe(elapsed, scope["method"], template, str(status[0]))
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


def log_extra(record: logging.LogRecord) -> dict[str, Any]:
    """The ``extra=`` fields of a record (for the JSON formatter)."""
    skip = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime", "taskName", "color_message"}
    return {k: v for k, v in record.__dict__.items() if k not in skip}
