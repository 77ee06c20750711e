"""/v1/jobs: poll and cancel learning jobs."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from service.deps import CoreDep
from service.problems import problem_responses
from service.schemas import JobPublic
from service.store import JobRow

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

JobId = Annotated[str, Path(max_length=64, description="A job id from POST /v1/models.")]


def public(row: JobRow) -> JobPublic:
    return JobPublic(id=row.id, model_id=row.model_id, state=row.state, progress=row.progress, stage=row.stage,
                     error=row.error, created_at=row.created_at, started_at=row.started_at,
                     finished_at=row.finished_at)


@router.get("/{job_id}", response_model=JobPublic, responses=problem_responses(401, 404, 422, 500))
def get_job(job_id: JobId, core: CoreDep) -> JobPublic:
    """State, progress (0..1) and current stage of a learning job; `error` when it failed."""
    return public(core.get_job(job_id))


@router.delete("/{job_id}", response_model=JobPublic, responses=problem_responses(401, 404, 409, 422, 500))
def cancel_job(job_id: JobId, core: CoreDep) -> JobPublic:
    """Cancel a queued or running job; its worker process is stopped before this returns."""
    return public(core.cancel_job(job_id))
