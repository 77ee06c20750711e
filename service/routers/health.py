"""Liveness, readiness and metrics: open even when an API key is configured.

``/readyz`` says *why* it is not ready (the database is not reachable, the storage is full, the
data directory is read-only, the queue is not reachable) and nothing more: no path, pid or other
internal of the host.  The details are in the service's log.
"""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from service import metrics as m
from service.deps import CoreDep
from service.problems import problem_responses
from service.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, responses=problem_responses(500))
def healthz() -> Health:
    """The process is alive and answering."""
    return Health(status="ok")


@router.get("/readyz", response_model=Ready, responses=problem_responses(500, 503))
def readyz(core: CoreDep) -> Ready:
    """The store is reachable and has room (database readable; embedded form: data directory writable
    with free space), and so is the queue in the queue form."""
    return Ready(status="ready", **core.readiness())


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                     "description": "Prometheus text exposition format."}, **problem_responses(500)},
)
def metrics(core: CoreDep) -> Response:
    """Request latency by route, learning jobs finished, jobs and models by state, runner occupancy."""
    body, content_type = m.render(core)
    return Response(body, media_type=content_type)
