"""Liveness, readiness and metrics: open even when an API key is configured."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from service import metrics as m
from service.deps import CoreDep
from service.problems import ServiceError, problem_responses
from service.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, responses=problem_responses(500))
def healthz() -> Health:
    """The process is alive and answering."""
    return Health(status="ok")


@router.get("/readyz", response_model=Ready, responses=problem_responses(500, 503))
def readyz(core: CoreDep) -> Ready:
    """The store is reachable (database readable, data directory writable)."""
    try:
        core.store.ping()
        counts = core.store.model_counts()
    except Exception as exc:  # noqa: BLE001 - any failure means not ready
        raise ServiceError(503, f"the store is not reachable: {type(exc).__name__}: {exc}", slug="not-ready") from None
    stats = core.runner.stats()
    return Ready(status="ready", models=sum(counts.values()), jobs_running=stats.running, jobs_queued=stats.queued)


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={200: {"content": {m.CONTENT_TYPE.split(";")[0]: {"schema": {"type": "string"}}},
                     "description": "Prometheus text format 0.0.4."}, **problem_responses(500)},
)
def metrics(request: Request, core: CoreDep) -> PlainTextResponse:
    """Request latency by route, jobs and models by state, runner occupancy."""
    s = core.runner.stats()
    text = request.app.state.metrics.render(
        job_counts=core.store.job_counts(),
        model_counts=core.store.model_counts(),
        runner={"running": s.running, "queued": s.queued, "max_running": s.max_running, "max_queued": s.max_queued},
    )
    return PlainTextResponse(text, media_type=m.CONTENT_TYPE)
